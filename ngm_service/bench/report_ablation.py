"""The "Ablation" section of ``benchmarks/report.py`` (``ablation`` records).

Per scene (and poses), the newest run of each variant of ``ngm-bench ablation``: F1 when the
stream ended and after settling, the training it got, and the plot of F1 against seconds since
the stream started (stream end, then end + settle time).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ngm_service.bench.baselines.plots import _num, _pyplot, _save
from ngm_service.bench.report_tables import Record, fmt, latest_per_config, provenance, table

COMMAND = "ngm-bench ablation --scene SPEC [--poses gt|drift-closed] --json"
_HEADER = (
    "scene",
    "poses",
    "variant",
    "F1 end",
    "F1 settled",
    "stream s",
    "settle s",
    "end mesh s",
    "iterations end / settled",
    "fields",
)


def _row(r: Record) -> list[object]:
    return [
        r.get("suite_scene") or r.get("scene"),
        r.get("poses"),
        r.get("ablation"),
        fmt(r.get("end_f1_5cm")),
        fmt(r.get("settled_f1_5cm")),
        fmt(r.get("stream_s"), 1),
        fmt(r.get("settle_s"), 0),
        fmt(r.get("end_mesh_s"), 1),
        f"{r.get('end_iterations')} / {r.get('settled_iterations')}",
        r.get("fields"),
    ]


def plot_ablation(recs: Sequence[Record], path: Path) -> Path | None:
    """F1 against seconds since the stream started, one panel per scene, one line per variant
    (None when no record has both F1 values)."""
    scenes: dict[tuple, list[Record]] = {}
    for r in recs:
        if _num(r.get("end_f1_5cm")) and _num(r.get("settled_f1_5cm")) and _num(r.get("stream_s")):
            scenes.setdefault((r.get("scene"), r.get("poses")), []).append(r)
    if not scenes:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(scenes), figsize=(4.6 * len(scenes), 3.6), squeeze=False)
    for ax, ((scene, poses), group) in zip(axes[0], scenes.items(), strict=True):
        for r in group:
            t_end = float(r["stream_s"])
            t_set = t_end + float(r.get("settle_s") or 0.0)
            ax.plot([t_end, t_set], [r["end_f1_5cm"], r["settled_f1_5cm"]], marker="o",
                    label=str(r.get("ablation")))  # fmt: skip
        ax.set_xlabel("seconds since the stream started")
        ax.set_ylabel("F1 @ 5 cm")
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{str(scene).split('?')[0]} ({poses})", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    return _save(fig, path)


def section_ablation(
    res: dict[str, list[Record]],
    img: Path,
    img_ref: str,
    not_run: str = "_Not run yet: `{command}`._",
) -> list[str]:
    """Markdown lines of the ablation section (``img_ref``: how the report links ``img``;
    ``not_run``: the "Not run yet" template)."""
    recs = latest_per_config(res.get("ablation", []), extra=("ablation",))
    lines = ["## Ablation: the levers of the live map", ""]
    lines += [
        "Each variant is one `ngm-bench live` run with one kept lever turned off "
        "(docs/method.md): the explicit prior, keyframes on view change, fields planned from "
        "every 4th pixel row and column. Command: " + f"`{COMMAND}`.",
        "",
    ]
    if not recs:
        return [*lines, not_run.format(command=COMMAND), ""]
    lines += [*table([_row(r) for r in recs], _HEADER), ""]
    if plot_ablation(recs, img / "ablation_f1_vs_s.png") is not None:
        lines += [f"![F1 against seconds, each lever off]({img_ref}/ablation_f1_vs_s.png)", ""]
    return [*lines, *provenance(recs)]
