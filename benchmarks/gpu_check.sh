#!/usr/bin/env bash
# GPU check (issue 17): on CUDA, `ngm-bench speed` of the cpu and paper profiles (training and
# SDF throughput), the same bench on the CPU as the baseline, `ngm-bench live` of the paper
# profile (F1 of the map streamed at 30 Hz through a real service), and tests/gpu (parity, the
# engine end to end, host syncs). Prints ONE JSON object on stdout (the numbers, the bars of
# issue 17 and whether each is met) and appends it to benchmarks/results/<date>-gpu_check.json
# (kind "gpu_check"). Fails (exit 1) when a run failed, torch.compile fell back to eager, a
# test failed or a bar is not met.
#
# Installs nothing: it needs a CUDA machine with this repository installed (torch with CUDA).
# Without CUDA it prints {"skipped": true, ...} and exits 0. Budget: at most 10 minutes
# (speed 2 x 150 s, live 180 s, tests 120 s, each under `timeout`; about 6 in practice).
#
# Usage: bash benchmarks/gpu_check.sh [--no-record]
# Env:   NGM_GPU_CHECK_SCENE (default below), PYTHON (default: .venv/bin/python, else python3),
#        NGM_GPU_CHECK_SPEED_S / NGM_GPU_CHECK_LIVE_S / NGM_GPU_CHECK_TESTS_S (timeouts, s).
set -u -o pipefail

cd "$(dirname "${BASH_SOURCE[0]}")/.." || exit 1
RECORD=1
[[ "${1:-}" == "--no-record" ]] && RECORD=0
if [[ -z "${PYTHON:-}" ]]; then
  if [[ -x .venv/bin/python ]]; then PYTHON=.venv/bin/python; else PYTHON=python3; fi
fi
if ! command -v "$PYTHON" >/dev/null 2>&1; then
  echo "gpu_check: no python at '$PYTHON', skipped" >&2
  echo '{"skipped": true, "reason": "python not found", "device": null}'
  exit 0
fi
BIN_DIR="$(dirname "$(command -v "$PYTHON")")"
SCENE="${NGM_GPU_CHECK_SCENE:-synthetic:room?frames=300&seed=0}"
SPEED_S="${NGM_GPU_CHECK_SPEED_S:-150}"
LIVE_S="${NGM_GPU_CHECK_LIVE_S:-180}"
TESTS_S="${NGM_GPU_CHECK_TESTS_S:-120}"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
START=$(date +%s)

emit() {  # emit KEY=VALUE... : build, print (and record) the one JSON object
  RECORD="$RECORD" "$PYTHON" - "$@" <<'PY'
import json, os, sys
rec = {}
for arg in sys.argv[1:]:
    key, _, raw = arg.partition("=")
    try:
        rec[key] = json.loads(raw)
    except json.JSONDecodeError:
        rec[key] = raw
print(json.dumps(rec))
if os.environ.get("RECORD") == "1" and not rec.get("skipped"):
    try:
        from ngm_service.bench.baselines.results import append_result
        rec.setdefault("command", "bash benchmarks/gpu_check.sh")
        path = append_result("gpu_check", rec)
        print(f"recorded in {path}", file=sys.stderr)
    except Exception as exc:  # the JSON on stdout is the result; recording is best effort
        print(f"not recorded: {exc}", file=sys.stderr)
PY
}

# 1. Is there a usable CUDA device? (torch missing or no GPU: skip cleanly, exit 0.)
# The probe prints one tab-separated line of JSON literals: ok, reason, torch, cuda, gpu_name.
PROBE="$("$PYTHON" - <<'PY' 2>"$WORK/probe.err"
import json
try:
    import torch
except Exception as exc:
    row = [False, f"torch not importable: {exc}", None, None, None]
else:
    ok = bool(torch.cuda.is_available())
    name = torch.cuda.get_device_name(0) if ok else None
    reason = "" if ok else "torch.cuda.is_available() is False"
    row = [ok, reason, torch.__version__, torch.version.cuda, name]
print("\t".join(json.dumps(v) for v in row))
PY
)"
if [[ -z "$PROBE" ]]; then
  ERR="$(tr -d '"\\\n\t' <"$WORK/probe.err" | tail -c 200)"
  PROBE="false"$'\t'"\"python failed: $ERR\""$'\t'"null"$'\t'"null"$'\t'"null"
fi
IFS=$'\t' read -r OK REASON TORCH CUDA GPU_NAME <<<"$PROBE"
if [[ "$OK" != "true" ]]; then
  echo "gpu_check: no CUDA device, skipped: $REASON" >&2
  emit skipped=true "reason=$REASON" "torch=$TORCH" device=cpu \
    || echo '{"skipped": true, "reason": "python failed", "device": null}'
  exit 0
fi

# 2. Throughput of both profiles on CUDA, the CPU baseline from the same command, and the live
#    F1 of the paper profile (streamed at 30 Hz through a real service; NGM_DEVICE=cuda).
run_bench() {  # run_bench NAME TIMEOUT_S ARGS...: $WORK/NAME.out / .err / .rc
  local name=$1 limit=$2
  shift 2
  timeout "$limit" "$BIN_DIR/ngm-bench" "$@" >"$WORK/$name.out" 2>"$WORK/$name.err"
  echo $? >"$WORK/$name.rc"
}
echo "gpu_check: $GPU_NAME: ngm-bench speed (cpu + paper on CUDA, cpu on CPU), live (paper)" >&2
NGM_DEVICE=cuda run_bench speed_cuda "$SPEED_S" speed --profiles cpu,paper --device cuda \
  --json --no-record
run_bench speed_cpu "$SPEED_S" speed --profiles cpu --device cpu --json --no-record
NGM_DEVICE=cuda run_bench live "$LIVE_S" live --scene "$SCENE" --profile paper --settle-s 10 \
  --json --no-record --quiet
mapfile -t METRICS < <("$PYTHON" benchmarks/gpu_check_summary.py "$WORK")

# 3. CPU-vs-CUDA parity tests (exit 5 = none collected counts as a pass).
if [[ -d tests/gpu ]]; then
  timeout "$TESTS_S" "$PYTHON" -m pytest tests/gpu -m gpu -q -p no:cacheprovider \
    >"$WORK/pytest.out" 2>&1
  PYTEST_RC=$?
  PYTEST_SUMMARY="$(tail -n 1 "$WORK/pytest.out" | tr -d '"\\' | cut -c1-200)"
else
  PYTEST_RC=5
  PYTEST_SUMMARY="tests/gpu not found"
fi
# torch.compile falls back to eager with only a warning (core/compiled.py): on a card that is a
# failure of this check (the CUDA image needs a compiler and Python headers for Triton).
FALLBACKS="$(cat "$WORK"/*.err 2>/dev/null | grep -c 'torch.compile of .* failed, using eager')"
COMPILED=true
[[ "${FALLBACKS:-0}" -gt 0 ]] && COMPILED=false
[[ $COMPILED == true ]] || echo "gpu_check: FAILED: $FALLBACKS torch.compile fallbacks to eager" >&2
RUNS_OK=true
for name in speed_cuda speed_cpu live; do
  if [[ "$(cat "$WORK/$name.rc" 2>/dev/null)" != "0" ]]; then
    RUNS_OK=false
    echo "gpu_check: FAILED: ngm-bench $name: $(tail -n 3 "$WORK/$name.err" | tr '\n' ' ')" >&2
  fi
done
BARS_MET=false
printf '%s\n' "${METRICS[@]}" | grep -qx 'bars_met=true' && BARS_MET=true
[[ $BARS_MET == true ]] || echo "gpu_check: a bar of issue 17 is not met (see \"bars\")" >&2

emit skipped=false device=cuda "gpu_name=$GPU_NAME" "torch=$TORCH" "cuda=$CUDA" \
  "scene=$SCENE" "${METRICS[@]}" "compiled=$COMPILED" "compile_fallbacks=${FALLBACKS:-0}" \
  "runs_ok=$RUNS_OK" "pytest_rc=$PYTEST_RC" "pytest=$PYTEST_SUMMARY" \
  "wall_s=$(( $(date +%s) - START ))"
# Exit non-zero when something ran and failed or a bar is not met; the JSON is printed either way.
[[ $RUNS_OK == true && $COMPILED == true && $BARS_MET == true \
  && ( $PYTEST_RC -eq 0 || $PYTEST_RC -eq 5 ) ]]
