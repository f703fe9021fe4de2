"""Turn ``benchmarks/results/*.json`` into ``docs/benchmarks.md`` with tables and PNG plots.

Usage: ``python benchmarks/report.py [--results benchmarks/results] [--out docs/benchmarks.md]``.

Every table is followed by the machine, the device and the commands of the records it shows.
A result kind that has no record yields a "not measured yet" line, never an error. The record
fields each section reads are listed in ``docs/baselines.md`` ("Result records"); when several
records share a configuration only the newest is shown.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # running as a script from a checkout
    sys.path.insert(0, str(ROOT))

from ngm_service.bench.baselines.plots import (  # noqa: E402
    plot_f1_vs_time,
    plot_latency_hist,
    plot_loop_series,
    plot_scale,
)
from ngm_service.bench.baselines.results import load_results  # noqa: E402

Record = dict[str, Any]
_ID_FIELDS = ("method", "scene", "mode", "profile", "voxel_m", "poses", "n_points", "device")
_NOT_MEASURED = "_Not measured yet{hint}._"
_IMG = "@IMG@"  # replaced by the PNG folder relative to the report


def latest_per_config(records: Sequence[Record]) -> list[Record]:
    """Keep the newest record of each configuration (same identifying fields), oldest first."""
    by_key: dict[tuple, Record] = {}
    for rec in sorted(records, key=lambda r: str(r.get("timestamp", ""))):
        by_key[tuple(str(rec.get(k)) for k in _ID_FIELDS)] = rec
    return sorted(by_key.values(), key=lambda r: str(r.get("timestamp", "")))


def fmt(value: Any, digits: int = 3) -> str:
    """A table cell: numbers rounded, missing values as an en dash."""
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        if math.isnan(value):
            return "–"
        return (
            f"{value:.{digits}g}"
            if abs(value) >= 1e4
            else f"{value:.{digits}f}".rstrip("0").rstrip(".")
        )
    return str(value).replace("|", "\\|")


def ms_per_frame(rec: Record) -> float | None:
    """Mapping time per frame in ms, whichever field the record uses (else train_s / frames)."""
    for key in ("ms_per_frame", "integrate_ms_per_frame", "time_per_frame_ms"):
        if isinstance(rec.get(key), int | float):
            return float(rec[key])
    frames = rec.get("n_frames", rec.get("frames"))
    if isinstance(rec.get("train_s"), int | float) and isinstance(frames, int) and frames > 0:
        return 1e3 * float(rec["train_s"]) / frames
    return None


def variant(rec: Record) -> str | None:
    """The profile of our map, or the voxel size of a TSDF."""
    if rec.get("profile"):
        return str(rec["profile"])
    voxel = rec.get("voxel_m")
    return f"{100 * voxel:g} cm" if isinstance(voxel, int | float) else None


def table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> list[str]:
    """A Markdown table."""
    if any(len(row) != len(header) for row in rows):
        raise ValueError("every row needs one cell per column")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(c) for c in row) + " |" for row in rows]
    return lines


def provenance(records: Sequence[Record]) -> list[str]:
    """Machine, device, load and command lines naming where the records of a table came from."""
    out: list[str] = []
    seen: dict[tuple[str, str], list[float]] = {}
    for rec in records:
        m = rec.get("machine") or {}
        m = m if isinstance(m, dict) else {"platform": str(m)}
        machine = (
            f"{m.get('cpu_model', '?')}, {m.get('cpu_count', '?')} CPUs, {m.get('platform', '?')}"
        )
        device = str(rec.get("device", "unknown"))
        if rec.get("gpu_name"):
            device += f" ({rec['gpu_name']})"
        loads = seen.setdefault((machine, device), [])
        if isinstance(m.get("load_avg_1m"), int | float):
            loads.append(float(m["load_avg_1m"]))
    for (machine, device), loads in seen.items():
        load = f"; 1-min load average {min(loads):g}–{max(loads):g}" if loads else ""
        out.append(f"- Machine: {machine}; device: {device}{load}")
    commands = dict.fromkeys(str(r.get("command", "unknown")) for r in records)
    out += [f"- Command: `{c}`" for c in commands]
    return [*out, ""]


def section_quality(res: dict[str, list[Record]], img: Path) -> list[str]:
    """F1 of ours and TSDF with ground-truth poses, and the F1-vs-time-per-frame plot."""
    recs = [r for r in res.get("quality", []) if r.get("method") != "tsdf"]
    recs += [r for r in res.get("tsdf", []) if r.get("mode", "quality") == "quality"]
    recs = latest_per_config(recs)
    lines = ["## Quality: ours vs TSDF", ""]
    if not recs:
        return [*lines, _NOT_MEASURED.format(hint=": run `ngm-bench quality --baseline tsdf`"), ""]
    if not any(r.get("method") not in ("tsdf", None) for r in recs):
        lines += [_NOT_MEASURED.format(hint=" for ours (`ngm-bench quality`); TSDF only"), ""]
    rows = [
        [
            r.get("scene"),
            r.get("method", "?"),
            variant(r),
            r.get("poses"),
            r.get("n_frames", r.get("frames")),
            r.get("f1_5cm"),
            r.get("acc_cm"),
            r.get("comp_cm"),
            ms_per_frame(r),
        ]
        for r in sorted(recs, key=lambda r: (str(r.get("scene")), str(r.get("method"))))
    ]
    hdr = [
        "scene",
        "method",
        "profile / voxel",
        "poses",
        "frames",
        "F1@5cm",
        "acc cm",
        "comp cm",
        "ms/frame",
    ]
    lines += [*table(rows, hdr), "", *provenance(recs)]
    png = plot_f1_vs_time(recs, img / "f1_vs_time.png", ms_per_frame)
    if png:
        lines += [f"![F1 vs time per frame]({_IMG}/{png.name})", ""]
    return lines


def section_loop(res: dict[str, list[Record]], img: Path) -> list[str]:
    """Loop-closure table (ours immediate vs TSDF re-integration vs single field) and plot."""
    recs = list(res.get("loop", []))
    recs += [r for r in res.get("tsdf", []) if r.get("mode") == "loop"]
    recs = latest_per_config(recs)
    lines = ["## Loop closure", ""]
    if not recs:
        return [*lines, _NOT_MEASURED.format(hint=": run `ngm-bench loop`"), ""]
    rows = [
        [
            r.get("scene"),
            r.get("method"),
            variant(r),
            r.get("f1_gt_poses"),
            r.get("f1_drifted"),
            r.get("f1_after_update"),
            r.get("f1_final", r.get("f1_reintegrated")),
            r.get("time_to_consistent_s", r.get("reintegrate_s", r.get("update_s"))),
        ]
        for r in recs
    ]
    hdr = [
        "scene",
        "method",
        "profile / voxel",
        "F1 GT poses",
        "F1 drifted",
        "F1 right after update",
        "F1 consistent",
        "time to consistent map, s",
    ]
    lines += [*table(rows, hdr), "", *provenance(recs)]
    png = plot_loop_series(recs, img / "loop_f1.png")
    lines += [f"![F1 around the loop closure]({_IMG}/{png.name})", ""] if png else []
    return lines


def section_generic(title: str, kind: str, res: dict[str, list[Record]], hint: str) -> list[str]:
    """A table of every scalar field of the records of ``kind``."""
    recs = latest_per_config(res.get(kind, []))
    lines = [f"## {title}", ""]
    if not recs:
        return [*lines, _NOT_MEASURED.format(hint=f": {hint}"), ""]
    skip = {"kind", "command", "machine", "timestamp", "device"}
    cols = list(
        dict.fromkeys(
            k
            for r in recs
            for k, v in r.items()
            if k not in skip and (v is None or isinstance(v, str | int | float | bool))
        )
    )
    rows = [[r.get(c) for c in cols] for r in recs]
    return [*lines, *table(rows, cols), "", *provenance(recs)]


def section_query(res: dict[str, list[Record]], img: Path) -> list[str]:
    """Query latency table and histogram."""
    lines = section_generic("Query latency", "query", res, "run `ngm-bench query`")
    lines[-1:-1] = _latency_rows(latest_per_config(res.get("query", [])))
    png = plot_latency_hist(latest_per_config(res.get("query", [])), img / "query_latency.png")
    return [*lines, f"![Query latency histogram]({_IMG}/{png.name})", ""] if png else lines


def _latency_rows(recs: Sequence[Record]) -> list[str]:
    """Per-request latencies of ``ngm-bench query`` records (nested ``ingest``/``sdf`` dicts)."""
    rows = []
    for r in recs:
        for name, lat in (r.get("ingest_640x480") or {}).items():
            rows.append([f"keyframe 640x480 ack ({name})", lat.get("p50_ms"), lat.get("p99_ms")])
        for n, lat in (r.get("sdf") or {}).items():
            rows.append([f"SDF {n} points", lat.get("p50_ms"), lat.get("p99_ms")])
    return ["", *table(rows, ["request", "p50 ms", "p99 ms"]), ""] if rows else []


def section_scale(res: dict[str, list[Record]], img: Path) -> list[str]:
    """Time per frame over sequence length."""
    lines = section_generic(
        "Scale: cost over sequence length", "scale", res, "run `ngm-bench scale`"
    )
    png = plot_scale(latest_per_config(res.get("scale", [])), img / "scale.png", ms_per_frame)
    return (
        [*lines, f"![Time per frame vs sequence length]({_IMG}/{png.name})", ""] if png else lines
    )


def build_report(results_dir: Path, out_md: Path, img_dir: Path | None = None) -> str:
    """Write the Markdown report (and its PNGs) and return its text.

    Args:
        results_dir: Folder of the ``<date>-<kind>.json`` result files.
        out_md: Markdown file to write.
        img_dir: Folder of the PNGs; default ``<out_md folder>/img``.

    Returns:
        The Markdown text written.
    """
    img = img_dir or out_md.parent / "img"
    img.mkdir(parents=True, exist_ok=True)
    res = load_results(results_dir)
    for kind, recs in res.items():  # ngm-bench records of our map may omit the method
        for rec in recs:
            rec.setdefault("method", "tsdf" if kind == "tsdf" else "ours")
    n = sum(len(v) for v in res.values())
    lines = [
        "# Benchmarks",
        "",
        f"Generated by `python benchmarks/report.py` from {n} records in `{_shown(results_dir)}`. "
        "Do not edit by hand; re-run the benchmarks and this script.",
        "",
        *section_quality(res, img),
        *section_loop(res, img),
        *section_generic("Speed", "speed", res, "run `ngm-bench speed`"),
        *section_query(res, img),
        *section_scale(res, img),
        *section_generic(
            "GPU check", "gpu_check", res, "run `bash benchmarks/gpu_check.sh` on a CUDA machine"
        ),
    ]
    text = "\n".join(lines).replace(_IMG, _rel(img, out_md.parent)) + "\n"
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text(text, encoding="utf-8")
    return text


def _shown(path: Path) -> str:
    """``path`` relative to the repository when inside it, else as given."""
    try:
        return path.resolve().relative_to(ROOT).as_posix()
    except ValueError:
        return str(path)


def _rel(path: Path, start: Path) -> str:
    """``path`` relative to ``start`` (POSIX separators)."""
    return Path(os.path.relpath(path.resolve(), start.resolve())).as_posix()


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--results", type=Path, default=ROOT / "benchmarks" / "results")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "benchmarks.md")
    p.add_argument("--img", type=Path, default=None, help="PNG folder (default: <out>/../img)")
    args = p.parse_args(argv)
    build_report(args.results, args.out, args.img)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
