"""Turn ``benchmarks/results/*.json`` into ``docs/benchmarks.md`` with tables and PNG plots.

Usage: ``python benchmarks/report.py [--results benchmarks/results] [--out docs/benchmarks.md]``.

Every table is followed by the machine, the device and the commands of the records it shows.
A result kind that has no record yields a "Not run yet: <command>" line, never an error. The
record fields each section reads are listed in ``docs/baselines.md`` ("Result records"); when
several records share a configuration only the newest is shown.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # running as a script from a checkout
    sys.path.insert(0, str(ROOT))

from ngm_service.bench.baselines.plots import plot_f1_vs_time  # noqa: E402
from ngm_service.bench.baselines.results import load_results  # noqa: E402
from ngm_service.bench.bench_plots import (  # noqa: E402
    plot_graph_update,
    plot_latency,
    plot_loop_timeline,
    plot_scale,
)
from ngm_service.bench.report_ablation import section_ablation  # noqa: E402
from ngm_service.bench.report_live import section_live  # noqa: E402
from ngm_service.bench.report_slam import section_slam  # noqa: E402
from ngm_service.bench.report_soak import section_soak  # noqa: E402
from ngm_service.bench.report_tables import (  # noqa: E402
    Record,
    ends,
    fmt,
    latest_per_config,
    ms_per_frame,
    part,
    provenance,
    round_rate,
    table,
    variant,
)

_NOT_RUN = "_Not run yet: `{command}`._"
_IMG = "@IMG@"  # replaced by the PNG folder relative to the report


def section_quality(res: dict[str, list[Record]], img: Path) -> list[str]:
    """F1 of ours and TSDF with ground-truth poses, and the F1-vs-time-per-frame plot."""
    recs = [r for r in res.get("quality", []) if r.get("method") != "tsdf"]
    recs += [r for r in res.get("tsdf", []) if r.get("mode", "quality") == "quality"]
    recs = latest_per_config(recs)
    lines = ["## Quality: ours vs TSDF", ""]
    if not recs:
        return [*lines, _NOT_RUN.format(command="ngm-bench quality --scene SCENE"), ""]
    if not any(r.get("method") not in ("tsdf", None) for r in recs):
        lines += ["Ours: " + _NOT_RUN.format(command="ngm-bench quality --scene SCENE"), ""]
    if not any(r.get("method") == "tsdf" for r in recs):
        cmd = "python -m ngm_service.bench.baselines.tsdf --scene SCENE --json --record"
        lines += ["TSDF: " + _NOT_RUN.format(command=cmd), ""]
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
    """Loop closure: F1 and time to a consistent map for ours, the single-field ablation and
    TSDF (``ngm-bench loop`` records), the TSDF baseline's own loop runs, and the plot."""
    recs = latest_per_config([r for r in res.get("loop", []) if isinstance(r.get("ours"), dict)])
    lines = ["## Loop closure", ""]
    if not recs:
        lines += [_NOT_RUN.format(command="ngm-bench loop"), ""]
    else:
        lines += _loop_tables(recs)
        png = plot_loop_timeline(recs, img / "loop_f1.png")
        lines += [f"![F1 around the loop closure]({_IMG}/{png.name})", ""] if png else []
    tsdf = latest_per_config([r for r in res.get("tsdf", []) if r.get("mode") == "loop"])
    if tsdf:
        rows = [
            [
                r.get("scene"),
                variant(r),
                r.get("f1_gt_poses"),
                r.get("f1_drifted"),
                r.get("f1_after_update"),
                r.get("f1_reintegrated"),
                r.get("reintegrate_s"),
                ms_per_frame(r),
            ]
            for r in sorted(tsdf, key=lambda r: -float(r.get("voxel_m") or 0))
        ]
        hdr = ["scene", "voxel", "F1 GT poses", "F1 drifted", "F1 right after update"]
        hdr += ["F1 re-integrated", "re-integration s", "ms/frame"]
        lines += ["### TSDF baseline: drifted map and full re-integration", ""]
        lines += [*table(rows, hdr), "", *provenance(tsdf)]
    return lines


def _loop_tables(recs: Sequence[Record]) -> list[str]:
    """F1 and timing tables of ``ngm-bench loop`` records."""
    f1_rows, time_rows = [], []
    for r in recs:
        ours, sf, tsdf = part(r, "ours"), part(r, "single_field"), part(r, "tsdf")
        f1_rows.append(
            [
                r.get("scene"),
                r.get("profile"),
                ours.get("f1_gt"),
                ours.get("f1_drifted"),
                ours.get("f1_after_update"),
                f"{fmt(ours.get('f1_after_steps'))} ({fmt(ours.get('steps_after'))} steps)",
                sf.get("f1_gt"),
                sf.get("f1_after_update"),
                sf.get("f1_equal_time"),
                variant(tsdf),
                tsdf.get("f1_gt"),
                tsdf.get("f1_ghosted"),
                tsdf.get("f1_reintegrated"),
            ]
        )
        time_rows.append(
            [
                r.get("scene"),
                r.get("update_apply_ms"),
                tsdf.get("reintegrate_s"),
                sf.get("recover_s"),
                r.get("time_to_consistent_ratio"),
                ours.get("ratio_after_update_vs_gt"),
                ours.get("train_s"),
            ]
        )
    f1_hdr = ["scene", "profile", "ours GT poses", "ours drifted", "ours right after update"]
    f1_hdr += ["ours after more steps", "single field GT poses", "single field after update"]
    f1_hdr += ["single field equal time", "TSDF voxel", "TSDF GT poses", "TSDF ghosted"]
    f1_hdr += ["TSDF re-integrated"]
    t_hdr = ["scene", "ours: update applied, ms", "TSDF: re-integration, s"]
    t_hdr += ["single field: recovery, s", "TSDF time / ours"]
    t_hdr += ["ours F1 after update / GT", "ours train s"]
    return [
        "F1 @ 5 cm:",
        "",
        *table(f1_rows, f1_hdr),
        "",
        "Time to a consistent map after the loop closure:",
        "",
        *table(time_rows, t_hdr),
        "",
        *provenance(recs),
    ]


def section_generic(title: str, kind: str, res: dict[str, list[Record]], command: str) -> list[str]:
    """A table of every scalar field of the records of ``kind``."""
    recs = latest_per_config(res.get(kind, []))
    lines = [f"## {title}", ""]
    if not recs:
        return [*lines, _NOT_RUN.format(command=command), ""]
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


_INGEST_COLS = ("first_ms", "first_fields_added", "median_ms", "median_cpu_ms", "max_ms")


def section_speed(res: dict[str, list[Record]], img: Path) -> list[str]:
    """Training, ingest, graph-update and memory tables of the newest ``ngm-bench speed``."""
    recs = res.get("speed", [])
    lines = ["## Speed", ""]
    if not recs:
        return [*lines, _NOT_RUN.format(command="ngm-bench speed"), ""]
    r = recs[-1]
    profiles = r.get("profiles") or {}
    train = [
        [
            name,
            p.get("device"),
            f"{fmt(t.get('fields_per_step'))} x {fmt(t.get('rays_per_field'))}",
            t.get("points"),
            t.get("step_ms"),
            round_rate(t.get("points_per_s")),
            t.get("update_ms"),
            t.get("step_cpu_ms"),
            t.get("compile_active"),
            t.get("threads"),
        ]
        for name, p in profiles.items()
        for t in [part(p, "training")]
    ]
    hdr = ["profile", "device", "fields x rays", "points/step", "step ms", "points/s"]
    hdr += ["fwd+bwd+Adam ms", "step CPU ms", "compiled", "threads"]
    lines += ["Training step (median after warm-up, box room):", "", *table(train, hdr), ""]
    lines += _speed_sdf(profiles)
    ingest = [
        [name, *(i.get(k) for k in _INGEST_COLS)]
        for name, p in profiles.items()
        for i in [part(p, "ingest_640x480")]
    ]
    hdr = ["profile", "first keyframe ms", "fields it created", "median ms (next)"]
    hdr += ["median CPU ms", "max ms"]
    lines += ["Keyframe ingest, `Mapper.add_keyframe`, 640x480:", "", *table(ingest, hdr), ""]
    lines += _speed_graph_and_memory(r, profiles, img)
    return [*lines, *provenance([r])]


def _speed_sdf(profiles: Record) -> list[str]:
    rows = [
        [name, sdf.get("fields"), row.get("points"), row.get("median_ms"), rate, compiled]
        for name, p in profiles.items()
        for sdf in [part(p, "sdf")]
        for row in sdf.get("sizes") or []
        for rate, compiled in [(round_rate(row.get("points_per_s")), sdf.get("compile_active"))]
    ]
    if not rows:
        return []
    hdr = ["profile", "fields", "points", "median ms", "points/s", "compiled"]
    title = "Blended SDF without gradient (`Mapper.sdf`, uniform points among random fields):"
    return [title, "", *table(rows, hdr), ""]


def _speed_graph_and_memory(r: Record, profiles: Record, img: Path) -> list[str]:
    keys = ("fields", "keyframes", "moved", "median_ms", "min_ms", "max_ms")
    graph = [[g.get(k) for k in keys] for g in r.get("graph_update") or []]
    lines = ["Graph update, `Mapper.apply_graph_update`, every field moved:", ""]
    lines += [*table(graph, ["fields", "keyframes", "moved", "median ms", "min ms", "max ms"]), ""]
    png = plot_graph_update([r], img / "graph_update.png")
    lines += [f"![Graph-update apply time vs fields]({_IMG}/{png.name})", ""] if png else []
    mem = [
        [name, m.get("params_kib"), m.get("moments_kib"), m.get("slot_kib")]
        for name, p in profiles.items()
        for m in [part(p, "memory_per_field")]
    ]
    hdr = ["profile", "parameters KiB", "Adam moments KiB", "whole slot KiB"]
    lines += ["Memory per field:", "", *table(mem, hdr), ""]
    surf = [
        [s.get("scene"), s.get("fields"), s.get("gt_area_m2"), s.get("fields_per_m2")]
        + [part(s, "mb_per_m2").get(name) for name in profiles]
        for s in r.get("surface") or []
    ]
    if surf:
        hdr = ["scene (quality run)", "fields", "GT mesh m²", "fields/m²"]
        hdr += [f"MiB/m² ({name})" for name in profiles]
        lines += ["Memory per m² of surface (fields of the newest GT-pose quality run):", ""]
        lines += [*table(surf, hdr), ""]
    return lines


def section_query(res: dict[str, list[Record]], img: Path) -> list[str]:
    """Query latency: percentiles per request kind of ``ngm-bench query`` records, histogram."""
    recs = latest_per_config(res.get("query", []))
    lines = ["## Query latency", ""]
    if not recs:
        return [*lines, _NOT_RUN.format(command="ngm-bench query --connect ENDPOINT"), ""]
    lines += ["Round trips through `ngm_client` to a running service (Zenoh on loopback):"]
    lines += [*_latency_rows(recs), *provenance(recs)]
    png = plot_latency(recs, img / "query_latency.png")
    if not png:
        return [*lines, "_No latency histogram in these records (older `ngm-bench query`)._", ""]
    return [*lines, f"![Query latency histogram]({_IMG}/{png.name})", ""]


def _latency_rows(recs: Sequence[Record]) -> list[str]:
    """Per-request latencies of ``ngm-bench query`` records (nested ``ingest``/``sdf`` dicts)."""
    rows = []
    for r in recs:
        mode = f"{r.get('mode')} on {r.get('device')}"
        for name, lat in (r.get("ingest_640x480") or {}).items():
            label = f"keyframe 640x480 ack ({name.replace('_', ' ')})"
            rows.append([label, mode, lat.get("n"), lat.get("p50_ms"), lat.get("p99_ms")])
        for n, lat in (r.get("sdf") or {}).items():
            rows.append(
                [f"SDF {n} points", mode, lat.get("n"), lat.get("p50_ms"), lat.get("p99_ms")]
            )
    hdr = ["request", "service mode", "requests", "p50 ms", "p99 ms"]
    return ["", *table(rows, hdr), ""] if rows else [""]


def section_scale(res: dict[str, list[Record]], img: Path) -> list[str]:
    """Time per keyframe and memory over a long sequence (``ngm-bench scale``)."""
    recs = latest_per_config(res.get("scale", []))
    lines = ["## Scale: cost over sequence length", ""]
    if not recs:
        return [*lines, _NOT_RUN.format(command="ngm-bench scale"), ""]
    rows = []
    for r in recs:
        s = part(r, "summary")
        rows.append(
            [
                r.get("scene"),
                r.get("profile"),
                f"{fmt(r.get('frames_per_lap'))} x {fmt(r.get('laps'))}",
                r.get("keyframe_every"),
                r.get("iterations_per_keyframe"),
                s.get("keyframes_timed"),
                s.get("first_quarter_median_s"),
                s.get("last_quarter_median_s"),
                s.get("last_vs_first_ratio"),
                s.get("cpu_last_vs_first_ratio"),
                s.get("ms_per_frame"),
                ends(s, "fields"),
                ends(s, "rss_mb"),
                ends(s, "bank_mb"),
                ends(s, "store_mb"),
                r.get("truncated"),
            ]
        )
    hdr = ["scene", "profile", "frames x laps", "kf every", "steps/kf", "keyframes timed"]
    hdr += ["1st-quarter median s/kf", "last-quarter median s/kf", "last/first"]
    hdr += ["last/first, CPU time"]
    hdr += ["ms per input frame", "fields", "RSS MiB", "bank MiB", "keyframes MiB", "truncated"]
    lines += [*table(rows, hdr), "", *provenance(recs)]
    png = plot_scale(recs, img / "scale.png")
    return [*lines, f"![Time per keyframe and memory]({_IMG}/{png.name})", ""] if png else lines


def section_gpu(res: dict[str, list[Record]]) -> list[str]:
    """GPU check records, or the statement that the script has not run on a card yet."""
    cmd = "bash benchmarks/gpu_check.sh"
    lines = section_generic("GPU check", "gpu_check", res, cmd)
    if not any(r.get("skipped") is False for r in res.get("gpu_check", [])):
        lines += [
            f"`{cmd}` is ready (its syntax, its no-CUDA fallback and its CUDA branch with a fake "
            "torch are tested in `tests/bench/test_report.py`) but has not been run on a card "
            "yet: no GPU was lent to this work. Every number above is from the CPU named under "
            "its table.",
            "",
        ]
    return lines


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
        *section_live(res, _NOT_RUN),
        *section_ablation(res, img, _IMG, _NOT_RUN),
        *section_quality(res, img),
        *section_loop(res, img),
        *section_slam(res, _NOT_RUN),
        *section_speed(res, img),
        *section_query(res, img),
        *section_scale(res, img),
        *section_soak(res, img, _IMG, _NOT_RUN),
        *section_gpu(res),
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
