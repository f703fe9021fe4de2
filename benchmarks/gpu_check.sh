#!/usr/bin/env bash
# GPU check (issue 5): the `paper` profile on CUDA over a fixed synthetic sequence, plus the
# CPU-vs-CUDA parity tests in tests/gpu. Prints ONE JSON object on stdout (FPS, points/s, F1) and
# appends it to benchmarks/results/<date>-gpu_check.json (kind "gpu_check").
#
# Installs nothing: it needs a CUDA machine with this repository installed (torch with CUDA).
# Without CUDA it prints {"skipped": true, ...} and exits 0. Budget: at most 8 minutes
# (quality run 330 s + parity tests 120 s, each under `timeout`). FPS = frames / training seconds
# when ngm-bench reports no fps of its own.
#
# Usage: bash benchmarks/gpu_check.sh [--no-record]
# Env:   NGM_GPU_CHECK_SCENE (default below), PYTHON (default: .venv/bin/python, else python3),
#        NGM_GPU_CHECK_QUALITY_S / NGM_GPU_CHECK_TESTS_S (timeouts, seconds).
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
QUALITY_S="${NGM_GPU_CHECK_QUALITY_S:-330}"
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

# 2. The paper profile on CUDA over the fixed sequence (the settings honour NGM_DEVICE).
echo "gpu_check: $GPU_NAME: ngm-bench quality --profile paper --scene '$SCENE'" >&2
# --max-minutes lets the run stop ingesting and still mesh + evaluate; timeout is the backstop.
BENCH_ARGS=(quality --profile paper --device cuda --scene "$SCENE" --max-minutes 4 --json)
[[ $RECORD -eq 1 ]] || BENCH_ARGS+=(--no-record)
NGM_DEVICE=cuda timeout "$QUALITY_S" "$BIN_DIR/ngm-bench" "${BENCH_ARGS[@]}" \
  >"$WORK/quality.out" 2>"$WORK/quality.err"
QUALITY_RC=$?
# The first JSON value printed (a record or a list of them): fps, points/s, F1 as JSON literals.
METRICS="$("$PYTHON" - "$WORK/quality.out" <<'PY'
import json, sys
text = open(sys.argv[1], encoding="utf-8").read()
rec = None
for start in [i for i, c in enumerate(text) if c in "{["][:200]:
    try:
        rec = json.JSONDecoder().raw_decode(text[start:])[0]
        break
    except json.JSONDecodeError:
        continue
if isinstance(rec, list):
    rec = rec[-1] if rec else None
rec = rec if isinstance(rec, dict) else {}
def pick(*keys):
    for k in keys:
        if isinstance(rec.get(k), (int, float)):
            return rec[k]
    return None
fps = pick("fps", "frames_per_s")
frames, train_s = pick("frames", "n_frames"), pick("train_s")
if fps is None and frames and train_s:
    fps = frames / train_s  # frames mapped per second of training
row = [fps, pick("points_per_s", "train_points_per_s"), pick("f1_5cm"), rec.get("truncated")]
print("\t".join(json.dumps(v) for v in row))
PY
)"
IFS=$'\t' read -r FPS POINTS_PER_S F1 TRUNCATED <<<"${METRICS:-null	null	null	null}"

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
QUALITY_TAIL="$(tail -n 3 "$WORK/quality.err" | tr -d '"\\' | tr '\n' ' ' | cut -c1-300)"
# torch.compile falls back to eager with only a warning (core/compiled.py): on a card that is a
# failure of this check (the CUDA image needs a compiler and Python headers for Triton).
FALLBACKS="$(grep -c 'torch.compile of .* failed, using eager' "$WORK/quality.err" || true)"
COMPILED=true
[[ "${FALLBACKS:-0}" -gt 0 ]] && COMPILED=false
[[ $COMPILED == true ]] || echo "gpu_check: FAILED: $FALLBACKS torch.compile fallbacks to eager" >&2

emit skipped=false device=cuda "gpu_name=$GPU_NAME" "torch=$TORCH" "cuda=$CUDA" \
  "scene=$SCENE" profile=paper "fps=$FPS" "points_per_s=$POINTS_PER_S" "f1_5cm=$F1" \
  "truncated=$TRUNCATED" "quality_rc=$QUALITY_RC" "compiled=$COMPILED" \
  "compile_fallbacks=${FALLBACKS:-0}" \
  "quality_stderr_tail=$QUALITY_TAIL" "pytest_rc=$PYTEST_RC" "pytest=$PYTEST_SUMMARY" \
  "wall_s=$(( $(date +%s) - START ))"
# Exit non-zero when something ran and failed, so CI notices; the JSON is printed either way.
[[ $QUALITY_RC -eq 0 && $COMPILED == true && ( $PYTEST_RC -eq 0 || $PYTEST_RC -eq 5 ) ]]
