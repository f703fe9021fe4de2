"""The "SLAM front-end" section of ``benchmarks/report.py`` (``slam`` records of
``ngm-bench slam``).

One row per scene and camera rate (the newest record of each): ATE RMSE before and after the
loop closures (SE(3)-aligned, no scale), as a share of the path, closures, frames tracked /
skipped / lost, front-end frames per second, and the final map's F1 beside the same keyframes
mapped at ground-truth poses. "bar met" applies issue 24's bars to the record: ATE after
closure <= 3 cm and <= 0.5 % of the path, at least one closure accepted, ATE after <= half of
before, F1 >= 0.95x the ground-truth-pose map, no frame lost, and >= 15 frames/s alone (no
service; the rate beside the service is a lower bound of it) or >= 50 % of the frames
tracked at a rate.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ngm_service.bench.baselines.plots import _num
from ngm_service.bench.report_tables import Record, latest_per_config, provenance, table

COMMAND = "ngm-bench slam --scene 'synthetic:apartment?rooms=4&noise=1' [--rate 30] --json"
ATE_BAR_CM, ATE_BAR_PCT, FPS_BAR, F1_RATIO_BAR = 3.0, 0.5, 15.0, 0.95
_HEADER = (
    "scene",
    "Hz",
    "ATE cm: before → after closure",
    "% of path",
    "closures accepted / rejected / pruned",
    "frames tracked / skipped / lost",
    "keyframes",
    "front-end fps: alone / beside the service",
    "F1@5cm (GT poses)",
    "bar met",
)


def bar_met(r: Record) -> bool | None:
    """Issue 24's bars on one record (None when a number is missing)."""
    keys = ("ate_rmse_cm", "ate_rmse_cm_before_closure", "ate_pct_path", "f1_5cm",
            "f1_5cm_gt_poses", "frontend_fps")  # fmt: skip
    if not all(_num(r.get(k)) for k in keys):
        return None
    frames = r.get("frames") or 0
    fps = max(r["frontend_fps"], r.get("frontend_fps_alone") or 0.0)
    speed = fps >= FPS_BAR if not r.get("rate") else (r.get("frames_tracked") or 0) >= 0.5 * frames
    return bool(
        r["ate_rmse_cm"] <= ATE_BAR_CM
        and r["ate_pct_path"] <= ATE_BAR_PCT
        and (r.get("loop_closures_accepted") or 0) >= 1
        and r["ate_rmse_cm"] <= 0.5 * r["ate_rmse_cm_before_closure"]
        and r["f1_5cm"] >= F1_RATIO_BAR * r["f1_5cm_gt_poses"]
        and (r.get("frames_lost") or 0) == 0
        and speed
    )


def _pair(a: Any, b: Any, sep: str = " → ") -> str:
    f = lambda v: "–" if not _num(v) else f"{v:.2f}" if isinstance(v, float) else str(v)  # noqa: E731
    return f"{f(a)}{sep}{f(b)}"


def _row(r: Record) -> list[Any]:
    f1, gt = r.get("f1_5cm"), r.get("f1_5cm_gt_poses")
    return [
        f"`{r.get('scene')}`",
        r.get("rate") or "all",
        _pair(r.get("ate_rmse_cm_before_closure"), r.get("ate_rmse_cm")),
        r.get("ate_pct_path"),
        " / ".join(str(r.get(k, "–")) for k in
                   ("loop_closures_accepted", "loop_closures_rejected", "loop_closures_pruned")),
        " / ".join(str(r.get(k, "–")) for k in ("frames_tracked", "frames_skipped", "frames_lost")),
        r.get("keyframes"),
        _pair(r.get("frontend_fps_alone"), r.get("frontend_fps"), " / "),
        f"{f1:.3f} ({gt:.3f})" if _num(f1) and _num(gt) else "–",
        bar_met(r),
    ]  # fmt: skip


def section_slam(res: dict[str, list[Record]], not_run: str) -> list[str]:
    """The section's lines (a "not run yet" line when there is no ``slam`` record)."""
    recs: Sequence[Record] = latest_per_config(res.get("slam", []), extra=("rate",))
    lines = [
        "## SLAM front-end: a recording without poses",
        "",
        "`ngm-slam` tracks the frames of a dataset from its images alone (Open3D RGB-D odometry "
        "at 320x240, ORB + PnP loop candidates verified by a dense fit, Open3D pose graph) and "
        "streams keyframes, frame poses and graph updates to a service on the same machine; "
        "the dataset's poses only score it. ATE: RMSE over every tracked frame after SE(3) "
        "alignment (no scale), before the closures (odometry alone) and after. F1: the "
        "service's mesh after the settle time, beside the same keyframes mapped at "
        "ground-truth poses. Bars (issue 24): ATE after ≤ 3 cm and ≤ 0.5 % of the path, ≥ 1 "
        "closure, after ≤ half of before, F1 ≥ 0.95x, none lost, ≥ 15 fps alone or ≥ 50 % "
        "tracked at a rate. Front-end fps: frames tracked per second of tracking, alone "
        "(a pass with no service) and beside the service.",
        "",
        f"Command: `{COMMAND}`.",
        "",
    ]
    if not recs:
        return [*lines, not_run.format(command=COMMAND), ""]
    return [*lines, *table([_row(r) for r in recs], _HEADER), "", *provenance(recs)]
