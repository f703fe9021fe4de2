"""Matplotlib plots of ``ngm-bench`` loop, speed, scale and query records (for the report).

Each function writes one small PNG (Agg backend) and returns its path, or returns None and
writes nothing when the records hold nothing to plot. Record layouts: ``docs/baselines.md``
("Result records") and the ``ngm_service.bench`` module docstrings.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ngm_service.bench.baselines.plots import _num, _pyplot, _save  # one plot style

Record = dict[str, Any]

LOOP_METHODS = (("ours", "ours"), ("single_field", "single field"), ("tsdf", "TSDF"))
COLOURS = {"ours": "C0", "single_field": "C1", "tsdf": "C2"}  # the same in every panel


def _plain_log(axis: Any, subs: tuple[float, ...] = (1.0, 2.0, 5.0)) -> None:
    """Log axis labelled 2, 5, 10, 20 ... instead of 2x10^0 (small plots stay readable)."""
    from matplotlib.ticker import FuncFormatter, LogLocator

    axis.set_major_locator(LogLocator(base=10, subs=subs))
    axis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
    axis.set_minor_formatter(FuncFormatter(lambda v, _: ""))


def _part(r: Record, key: str) -> dict[str, Any]:
    return r[key] if isinstance(r.get(key), dict) else {}


def plot_loop_timeline(recs: Sequence[Record], path: Path) -> Path | None:
    """Left: F1 per keyframe (``timeline``) of each method, drifted up to the loop closure, then
    right after the update (end of the line) and after more work (star: ours after more steps,
    the single field after as many seconds, TSDF re-integrated). Right: F1 against seconds
    after the graph update (ours: apply time and more steps; TSDF: full re-integration; single
    field: its retraining ``curve``)."""
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    drawn = False
    for r in recs:
        tl = [p for p in r.get("timeline") or [] if isinstance(p, dict) and _num(p.get("keyframe"))]
        for key, name in LOOP_METHODS:
            line = [(p["keyframe"], p[key]) for p in tl if p.get("phase") != "after_steps"]
            line = [(x, y) for x, y in line if _num(y)]
            after = [(p["keyframe"], p[key]) for p in tl if p.get("phase") == "after_steps"]
            after = [(x, y) for x, y in after if _num(y)]
            c = COLOURS[key]
            if line:
                ax.plot(*zip(*line, strict=True), marker=".", color=c, label=name)
                if after:
                    ax.scatter(*zip(*after, strict=True), marker="*", s=90, color=c)
                drawn = True
        if _num(r.get("loop_frame")):
            ax.axvline(r["loop_frame"], color="grey", ls="--", lw=0.8)
        drawn |= _recovery(ax2, r)
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("keyframe (dashed: loop closure)")
    ax.set_ylabel("F1 @ 5 cm")
    ax.set_title("F1 over the sequence", fontsize=9)
    ax2.set_xscale("log")
    _plain_log(ax2.xaxis, subs=(1.0,))  # spans ms to minutes
    ax2.set_xlabel("seconds after the graph update (log)")
    ax2.set_ylabel("F1 @ 5 cm")
    ax2.set_title("time to a consistent map", fontsize=9)
    for a in (ax, ax2):
        a.grid(True, alpha=0.3)
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    return _save(fig, path)


def _recovery(ax: Any, r: Record) -> bool:
    """Right panel of :func:`plot_loop_timeline` for one loop record; True if it drew."""
    ours, tsdf, single = _part(r, "ours"), _part(r, "tsdf"), _part(r, "single_field")
    apply_s = r["update_apply_ms"] / 1e3 if _num(r.get("update_apply_ms")) else None
    points = [
        ("ours: update applied", apply_s, ours.get("f1_after_update"), "o", "ours"),
        ("ours: + more steps", ours.get("after_steps_s"), ours.get("f1_after_steps"), "*", "ours"),
        ("TSDF re-integrated", tsdf.get("reintegrate_s"), tsdf.get("f1_reintegrated"), "s", "tsdf"),
    ]
    drawn = False
    for label, t, f1, marker, key in points:
        if _num(t) and _num(f1) and t > 0:
            ax.scatter([t], [f1], marker=marker, s=70, color=COLOURS[key], label=label)
            drawn = True
    curve = [c for c in single.get("curve") or [] if len(c) == 2 and _num(c[0]) and c[0] > 0]
    curve = [c for c in curve if _num(c[1])]
    if curve:
        ax.plot(
            *zip(*curve, strict=True),
            marker=".",
            color=COLOURS["single_field"],
            label="single field retraining",
        )
        drawn = True
    return drawn


def plot_latency(recs: Sequence[Record], path: Path) -> Path | None:
    """Latency histograms of ``ngm-bench query`` records (``histogram`` of each request kind),
    one step line per kind on a log time axis."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 3.8))
    drawn = False
    for r in recs:
        for label, lat in _latency_entries(r):
            hist = lat.get("histogram") if isinstance(lat.get("histogram"), dict) else {}
            edges, counts = hist.get("edges") or [], hist.get("counts") or []
            if counts and len(edges) == len(counts) + 1 and sum(counts) > 0:
                share = [c / sum(counts) for c in counts]  # kinds have different sample counts
                ax.stairs(share, edges, label=f"{label} (n={sum(counts)})")
                drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xscale("log")
    _plain_log(ax.xaxis)
    ax.set_xlabel("round-trip latency, ms (log)")
    ax.set_ylabel("share of the requests of its kind")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def _latency_entries(r: Record) -> list[tuple[str, dict]]:
    out = []
    for name, lat in (r.get("ingest_640x480") or {}).items():
        if isinstance(lat, dict):
            out.append((f"keyframe ack, {name.replace('_', ' ')}", lat))
    for n, lat in (r.get("sdf") or {}).items():
        if isinstance(lat, dict):
            out.append((f"SDF {n} points", lat))
    return out


def plot_scale(recs: Sequence[Record], path: Path) -> Path | None:
    """Time per keyframe (ingest + training, and its running median) and memory along the
    sequence of ``ngm-bench scale`` records."""
    plt = _pyplot()
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    drawn = False
    for r in recs:
        s = [p for p in r.get("series") or [] if isinstance(p, dict) and _num(p.get("frame_s"))]
        if not s:
            continue
        x = [p["frame"] for p in s]
        label = f"{r.get('profile')}, {r.get('iterations_per_keyframe')} steps/kf"
        ax.plot(x, [p["frame_s"] for p in s], lw=0.6, alpha=0.5, label=f"{label}, per keyframe")
        ax.plot(x, _running_median([p["frame_s"] for p in s], 15), lw=1.5, label="running median")
        cpu = [p.get("cpu_s") for p in s]
        if all(_num(c) for c in cpu):  # process CPU time: what other load on the machine hides
            ax.plot(x, _running_median(cpu, 15), lw=1.5, label="process CPU s, running median")
        for key, name in (
            ("rss_mb", "process RSS"),
            ("bank_mb", "field bank"),
            ("store_mb", "keyframes"),
        ):
            ax2.plot(x, [p.get(key) for p in s], label=name)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("frame of the sequence")
    ax.set_ylabel("ingest + training per keyframe, s")
    ax.set_ylim(bottom=0)
    ax2.set_xlabel("frame of the sequence")
    ax2.set_ylabel("MiB")
    ax2.set_ylim(bottom=0)
    for a in (ax, ax2):
        a.grid(True, alpha=0.3)
        a.legend(fontsize=7)
    return _save(fig, path)


def _running_median(values: Sequence[float], window: int) -> list[float]:
    import statistics

    half = window // 2
    return [statistics.median(values[max(0, i - half) : i + half + 1]) for i in range(len(values))]


def plot_graph_update(recs: Sequence[Record], path: Path) -> Path | None:
    """Graph-update apply time against the number of fields (``graph_update`` of speed records)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    drawn = False
    for r in recs:
        rows = [g for g in r.get("graph_update") or [] if _num(g.get("median_ms"))]
        if rows:
            xs = [g["fields"] for g in rows]
            ax.errorbar(
                xs,
                [g["median_ms"] for g in rows],
                yerr=[
                    [g["median_ms"] - g.get("min_ms", g["median_ms"]) for g in rows],
                    [g.get("max_ms", g["median_ms"]) - g["median_ms"] for g in rows],
                ],
                marker="o",
                capsize=3,
                label=f"{r.get('device')}, {rows[0].get('keyframes')} keyframes",
            )
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xscale("log")
    ax.set_yscale("log")
    _plain_log(ax.yaxis)
    ax.set_xlabel("fields (all moved)")
    ax.set_ylabel("apply time, ms (median, min-max)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=7)
    return _save(fig, path)
