"""Markdown table helpers of ``benchmarks/report.py``: cells, tables, provenance lines.

Records are the dicts of ``benchmarks/results/*.json`` (``docs/baselines.md``, "Result records").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

Record = dict[str, Any]
ID_FIELDS = ("method", "scene", "mode", "profile", "voxel_m", "poses", "n_points", "device")
"""Fields that identify a configuration: the report shows the newest record of each."""


def latest_per_config(records: Sequence[Record], extra: Sequence[str] = ()) -> list[Record]:
    """Keep the newest record of each configuration (same identifying fields, and ``extra``
    ones), oldest first."""
    by_key: dict[tuple, Record] = {}
    for rec in sorted(records, key=lambda r: str(r.get("timestamp", ""))):
        by_key[tuple(str(rec.get(k)) for k in (*ID_FIELDS, *extra))] = rec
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
        if abs(value) >= 1e4:
            return f"{value:.{digits}g}"
        text = f"{value:.{digits}f}"
        return text.rstrip("0").rstrip(".") if "." in text else text  # 10 stays 10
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


def part(rec: Record, key: str) -> Record:
    """``rec[key]`` when it is a dict, else an empty dict (records from older versions)."""
    return rec[key] if isinstance(rec.get(key), dict) else {}


def round_rate(value: Any) -> Any:
    """Large rates as whole numbers (``fmt`` would write 3.93e+05)."""
    return round(value) if isinstance(value, float) and math.isfinite(value) else value


def ends(rec: Record, key: str) -> str:
    """``first → last`` of a scale summary quantity."""
    return f"{fmt(rec.get(f'{key}_first'))} → {fmt(rec.get(f'{key}_last'))}"
