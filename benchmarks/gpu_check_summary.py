"""Summarise the runs of ``benchmarks/gpu_check.sh`` as ``key=<JSON>`` lines (one per key).

Reads ``speed_cuda.out``, ``speed_cpu.out`` and ``live.out`` (each the ``--json`` record of an
``ngm-bench`` run) from the folder given, and prints per profile the training throughput, the
frames per second at the paper's 5 iterations per frame, the SDF throughput at 1M points, the
CPU baseline, the live F1 of the paper profile, the bars of issue 17 with ``bars_met``, and
each run's exit status and last lines of stderr.

Usage: python benchmarks/gpu_check_summary.py WORK_DIR
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

ITERATIONS_PER_FRAME = 5  # the paper's N_it
BARS = {  # issue 17, on a card
    "train_points_per_s_paper": 20e6,
    "fps_at_5_iterations_paper": 30.0,
    "sdf_points_per_s_paper": 50e6,
}


def first_record(path: Path) -> dict:
    """The first JSON object in a file (a record, or the last of a list); {} if none."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError:
        return {}
    for start in [i for i, c in enumerate(text) if c in "{["][:200]:
        try:
            rec = json.JSONDecoder().raw_decode(text[start:])[0]
        except json.JSONDecodeError:
            continue
        if isinstance(rec, list):
            rec = rec[-1] if rec else {}
        return rec if isinstance(rec, dict) else {}
    return {}


def run_outcome(work: Path, name: str) -> dict:
    """Exit status and the last lines of stderr of one run (what to read when it failed)."""

    def read(suffix: str) -> str:
        try:
            return (work / f"{name}.{suffix}").read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""

    rc = read("rc").strip()
    tail = " | ".join(read("err").strip().splitlines()[-3:])
    return {"rc": int(rc) if rc.lstrip("-").isdigit() else None, "stderr_tail": tail[-400:]}


def profile_numbers(speed: dict, name: str) -> dict:
    """Training and SDF throughput of one profile of a speed record (None where missing)."""
    prof = speed.get("profiles", {}).get(name, {})
    train, sdf = prof.get("training", {}), prof.get("sdf", {})
    step_ms = train.get("step_ms")
    sizes = sorted(sdf.get("sizes", []), key=lambda s: s.get("points", 0))
    return {
        "step_ms": step_ms,
        "train_points_per_s": train.get("points_per_s"),
        "fps_at_5_iterations": 1e3 / (ITERATIONS_PER_FRAME * step_ms) if step_ms else None,
        "sdf_points_per_s": sizes[-1].get("points_per_s") if sizes else None,
        "sdf_points": sizes[-1].get("points") if sizes else None,
        "compile_active": train.get("compile_active"),
    }


def summary(work: Path) -> dict:
    """Every number of the check, and the bars."""
    cuda, cpu = first_record(work / "speed_cuda.out"), first_record(work / "speed_cpu.out")
    live = first_record(work / "live.out")
    out = {
        "cuda_cpu_profile": profile_numbers(cuda, "cpu"),
        "cuda_paper_profile": profile_numbers(cuda, "paper"),
        "cpu_baseline": profile_numbers(cpu, "cpu"),
        "live_paper": {k: live.get(k) for k in ("end_f1_5cm", "settled_f1_5cm", "frames")},
    }
    paper = out["cuda_paper_profile"]
    got = {
        "train_points_per_s_paper": paper["train_points_per_s"],
        "fps_at_5_iterations_paper": paper["fps_at_5_iterations"],
        "sdf_points_per_s_paper": paper["sdf_points_per_s"],
    }
    out["bars"] = {
        k: {"bar": bar, "value": got[k], "met": got[k] is not None and got[k] >= bar}
        for k, bar in BARS.items()
    }
    out["bars_met"] = all(b["met"] for b in out["bars"].values())
    out["runs"] = {name: run_outcome(work, name) for name in ("speed_cuda", "speed_cpu", "live")}
    # the headline numbers of earlier records, so that reports keep reading them
    out["fps"] = paper["fps_at_5_iterations"]
    out["points_per_s"] = paper["train_points_per_s"]
    out["f1_5cm"] = live.get("end_f1_5cm")
    return out


def main(argv: list[str]) -> int:
    for key, value in summary(Path(argv[1])).items():
        print(f"{key}={json.dumps(value)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
