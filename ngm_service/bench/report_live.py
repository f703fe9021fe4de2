"""The "Live: what a user sees" section of ``benchmarks/report.py`` (``live`` records).

One row per scene (the newest ``ngm-bench live`` record of each scene and poses): the F1 of the
mesh fetched when the stream ended and after settling, the TSDF baseline's F1 beside them, the
mesh round trip, training iterations, steps per field and field-bank MiB per m² of GT surface;
then the newest ``ngm-bench suite`` summary (worst scenes, wall time against the budget).
"""

from __future__ import annotations

from collections.abc import Sequence

from ngm_service.bench.report_tables import Record, fmt, latest_per_config, provenance, table

COMMANDS = (
    "ngm-bench live --scene SPEC [--poses gt|drift-closed] [--rate 30] [--settle-s 10] --json",
    "ngm-bench suite --json",
)
INTRO = (
    "Each scene streams through a running `ngm-service serve` (continuous mode, its own Zenoh "
    "router) at the sensor rate, sent by the replay front-end with the keyframe images already "
    "in memory. The 2 cm mesh is fetched over Zenoh when the stream ends (what a user gets at "
    "once) and again after the settle time of further training; both are scored with the paper "
    "protocol (F1 at 5 cm). TSDF: Open3D at 2 cm on the same keyframes and poses at the same "
    "rate (for drift-closed, re-integrated at the corrected poses; ghosted: not re-integrated). "
    "Steps per field: median (min) optimiser steps of the map's fields."
)


def _name(r: Record) -> str:
    return str(r.get("suite_scene") or r.get("scene"))


def _whole(value: object) -> str:
    return fmt(round(value)) if isinstance(value, int | float) else fmt(value)


def _tsdf_cell(t: Record) -> str:
    f1 = fmt(t.get("f1_5cm"))
    if t.get("f1_5cm_ghosted") is None:
        return f1
    return f"{f1} (ghosted {fmt(t.get('f1_5cm_ghosted'))})"


def _row(r: Record) -> list[object]:
    t = r.get("tsdf") if isinstance(r.get("tsdf"), dict) else {}
    steps = " → ".join(
        f"{_whole(r.get(f'{p}field_steps_median'))} ({fmt(r.get(f'{p}field_steps_min'))})"
        for p in ("end_", "settled_")
    )
    return [
        _name(r),
        r.get("poses"),
        r.get("rate"),
        r.get("frames"),
        r.get("end_f1_5cm"),
        r.get("settled_f1_5cm"),
        _tsdf_cell(t),
        r.get("end_mesh_s"),
        f"{fmt(r.get('end_iterations'))} → {fmt(r.get('settled_iterations'))}",
        steps,
        r.get("map_mib_per_m2"),
        r.get("settle_s"),
    ]


_HEADER = [
    "scene",
    "poses",
    "Hz",
    "frames",
    "F1 end",
    "F1 settled",
    "TSDF F1",
    "mesh s (end)",
    "iterations end → settled",
    "steps/field end → settled",
    "MiB/m²",
    "settle s",
]


def _suite_lines(summaries: Sequence[Record]) -> list[str]:
    if not summaries:
        return []
    s = summaries[-1]
    wall = s.get("wall_s")
    minutes = f"{wall / 60:.1f} min" if isinstance(wall, int | float) else "–"
    budget = s.get("budget_s")
    line = (
        f"Newest suite: {fmt(s.get('scenes'))} scenes in {minutes}"
        + (f" (budget {budget / 60:g} min)" if isinstance(budget, int | float) else "")
        + f"; worst F1 at stream end {fmt(s.get('min_f1_5cm'))} ({s.get('min_f1_5cm_scene')}), "
        f"after settling {fmt(s.get('min_f1_5cm_settled'))} "
        f"({s.get('min_f1_5cm_settled_scene')}), TSDF {fmt(s.get('min_tsdf_f1_5cm'))} "
        f"({s.get('min_tsdf_f1_5cm_scene')})."
    )
    out = [line]
    for item in s.get("skipped") or []:
        out.append(f"Skipped {item.get('scene')}: {item.get('reason')}.")
    for item in s.get("failed") or []:
        out.append(f"Failed {item.get('scene')}: {item.get('error')}.")
    return [" ".join(out), ""]


def section_live(res: dict[str, list[Record]], not_run: str) -> list[str]:
    """Markdown lines of the live section (``not_run``: the "Not run yet" template)."""
    recs = latest_per_config(res.get("live", []))
    lines = ["## Live: what a user sees", "", INTRO, ""]
    lines += ["Commands: " + ", ".join(f"`{c}`" for c in COMMANDS) + ".", ""]
    if not recs:
        return [*lines, not_run.format(command=COMMANDS[1]), ""]
    lines += [*table([_row(r) for r in recs], _HEADER), ""]
    lines += _suite_lines(res.get("live_suite", []))
    return [*lines, *provenance(recs)]
