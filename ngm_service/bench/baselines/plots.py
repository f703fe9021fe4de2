"""Matplotlib plots of benchmark records for ``benchmarks/report.py`` (Agg backend, PNG files).

Each function takes result records (dicts, see ``docs/baselines.md``), writes one PNG and returns
its path, or returns None and writes nothing when the records hold nothing to plot.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

Record = dict[str, Any]
MsFn = Callable[[Record], float | None]


def _pyplot() -> Any:
    """``matplotlib.pyplot`` on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _num(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and v == v


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def _label(rec: Record) -> str:
    method = str(rec.get("method", "?"))
    if rec.get("profile"):
        method += f" {rec['profile']}"
    if _num(rec.get("voxel_m")):
        method += f" {100 * rec['voxel_m']:g} cm"
    return method


def plot_f1_vs_time(recs: Sequence[Record], path: Path, ms_fn: MsFn) -> Path | None:
    """F1 at 5 cm against mapping time per frame, one marker per record, one panel per scene."""
    pts = [(r, ms_fn(r)) for r in recs if _num(r.get("f1_5cm"))]
    pts = [(r, ms) for r, ms in pts if ms is not None and ms > 0]
    if not pts:
        return None
    plt = _pyplot()
    scenes = list(dict.fromkeys(str(r.get("scene")) for r, _ in pts))
    fig, axes = plt.subplots(1, len(scenes), figsize=(5.5 * len(scenes), 4), squeeze=False)
    for ax, scene in zip(axes[0], scenes, strict=True):
        for r, ms in pts:
            if str(r.get("scene")) != scene:
                continue
            marker = "s" if r.get("method") == "tsdf" else "o"
            ax.scatter([ms], [r["f1_5cm"]], marker=marker)
            ax.annotate(
                _label(r), (ms, r["f1_5cm"]), fontsize=7, xytext=(3, 3), textcoords="offset points"
            )
        ax.set_xscale("log")
        ax.set_xlabel("time per frame, ms (log)")
        ax.set_ylabel("F1 @ 5 cm")
        ax.set_title(scene[:60], fontsize=8)
        ax.grid(True, alpha=0.3)
    return _save(fig, path)


def plot_loop_series(recs: Sequence[Record], path: Path) -> Path | None:
    """F1 over the sequence around the loop closure, one line per method.

    Records with a ``series`` (list of ``{"frame", "f1_5cm"}``) are drawn as lines with the loop
    frame (``loop_frame``) marked; records without one are drawn as their three phases
    (drifted, right after the update, consistent).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for r in recs:
        series = [p for p in r.get("series") or [] if isinstance(p, dict)]
        pts = [(p.get("frame", p.get("t")), p.get("f1_5cm"), p.get("phase")) for p in series]
        pts = [(x, y, ph) for x, y, ph in pts if _num(x) and _num(y)]
        line = [(x, y) for x, y, ph in pts if ph != "reintegrated"]
        fixed = [(x, y) for x, y, ph in pts if ph == "reintegrated"]
        label = f"{_label(r)} ({r.get('scene')})"[:60]
        if line:
            (art,) = ax.plot(*zip(*line, strict=True), marker=".", label=label)
            drawn = True
            if fixed:  # a re-integration is not instantaneous: a separate marker, not the line
                ax.scatter(
                    *zip(*fixed, strict=True),
                    marker="*",
                    s=90,
                    color=art.get_color(),
                    label=f"{_label(r)} after full re-integration",
                )
            if _num(r.get("loop_frame")):
                ax.axvline(r["loop_frame"], color="grey", ls="--", lw=0.8)
    if drawn:
        ax.set_xlabel("frame")
    else:
        phases = ("f1_drifted", "f1_after_update", "f1_final")
        for r in recs:
            ys = [r.get(k, r.get("f1_reintegrated") if k == "f1_final" else None) for k in phases]
            xy = [(i, y) for i, y in enumerate(ys) if _num(y)]
            if xy:
                ax.plot(*zip(*xy, strict=True), marker="o", label=_label(r))
                drawn = True
        ax.set_xticks(range(3), ["drifted", "right after update", "consistent"])
    if not drawn:
        plt.close(fig)
        return None
    ax.set_ylabel("F1 @ 5 cm")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_latency_hist(recs: Sequence[Record], path: Path) -> Path | None:
    """Histogram of query latencies (``latencies_ms`` samples or ``histogram`` edges/counts)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for r in recs:
        label = f"{r.get('query', r.get('method', 'query'))} n={r.get('n_points', '?')}"
        lat = [v for v in r.get("latencies_ms") or [] if _num(v) and v > 0]
        hist = r.get("histogram") if isinstance(r.get("histogram"), dict) else None
        if lat:
            ax.hist(lat, bins=40, alpha=0.5, label=label)
            drawn = True
        elif hist and len(hist.get("edges", [])) == len(hist.get("counts", [])) + 1:
            edges, counts = hist["edges"], hist["counts"]
            ax.stairs(counts, edges, label=label)
            drawn = bool(counts)
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("latency, ms")
    ax.set_ylabel("queries")
    ax.legend(fontsize=7)
    return _save(fig, path)


def plot_scale(recs: Sequence[Record], path: Path, ms_fn: MsFn) -> Path | None:
    """Time per frame against sequence length (``series`` of ``{n_frames, ms_per_frame}``)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    drawn = False
    for r in recs:
        pts = [(p.get("n_frames", p.get("frame")), ms_fn(p)) for p in r.get("series") or []]
        pts = [(x, y) for x, y in pts if _num(x) and y is not None]
        if not pts and _num(r.get("n_frames")) and ms_fn(r) is not None:
            pts = [(r["n_frames"], ms_fn(r))]
        if pts:
            ax.plot(*zip(*pts, strict=True), marker=".", label=_label(r))
            drawn = True
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("frames processed")
    ax.set_ylabel("time per frame, ms")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    return _save(fig, path)
