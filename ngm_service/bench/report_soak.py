"""The "Soak" section of ``benchmarks/report.py`` (``soak`` records of ``ngm-bench soak``).

One row per run length (the newest record of each): SDF latency, errors, wrong answers, the
map's growth, RSS when the map stopped growing and after, checkpoints and the log on disk, and
whether the issue's bar is met (RSS max / RSS at the stop <= 1.5, no error, no wrong answer,
SDF p99 <= 100 ms). The plot is the timeline of the longest newest run: RSS (and the field
bank and keyframe images in RAM), fields and keyframes, SDF p99 per window, and MiB on disk.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ngm_service.bench.baselines.plots import _num, _pyplot, _save
from ngm_service.bench.report_tables import Record, fmt, latest_per_config, provenance, table

COMMAND = "ngm-bench soak --seconds 1800"
RSS_RATIO_BAR = 1.5
P99_BAR_MS = 100.0
_HEADER = (
    "run s",
    "clients x points",
    "ingest Hz",
    "queries",
    "SDF p50 / p99 ms",
    "worst window p99 ms",
    "BUSY",
    "errors",
    "wrong answers",
    "fields",
    "keyframes",
    "map stops growing, s",
    "RSS MiB: start → at stop → max",
    "RSS max / at stop",
    "peak RSS (VmHWM) / at stop",
    "ingest backlog max",
    "checkpoints written / kept",
    "log MiB: max / end",
    "log segments deleted",
    "bar met",
)


def _errors(r: Record) -> int:
    counts = [*(r.get("errors") or {}).values(), *(r.get("ingest_errors") or {}).values()]
    return sum(int(v) for v in counts)


def bar_met(r: Record) -> bool | None:
    """The issue's bar on a record (None when its RSS ratio was not judged)."""
    ratio = r.get("rss_max_over_start_after_growth")
    if not _num(ratio) or not _num(r.get("sdf_p99_ms")):
        return None
    ok = _errors(r) == 0 and r.get("wrong_answers") == 0
    return bool(ok and ratio <= RSS_RATIO_BAR and r["sdf_p99_ms"] <= P99_BAR_MS)


def _row(r: Record) -> list[Any]:
    rss = " → ".join(fmt(r.get(k), 0) for k in ("rss_mb_start", "rss_mb_at_growth_stop"))
    return [
        fmt(r.get("seconds"), 0),
        f"{r.get('clients')} x {r.get('points')}",
        r.get("ingest_hz"),
        r.get("queries"),
        f"{fmt(r.get('sdf_p50_ms'), 1)} / {fmt(r.get('sdf_p99_ms'), 1)}",
        fmt(r.get("sdf_p99_ms_window_max"), 1),
        r.get("busy"),
        _errors(r),
        r.get("wrong_answers"),
        r.get("fields_end"),
        r.get("keyframes_end"),
        fmt(r.get("map_stopped_growing_s"), 0),
        f"{rss} → {fmt(r.get('rss_mb_max'), 0)}",
        r.get("rss_max_over_start_after_growth"),
        r.get("rss_peak_over_start_after_growth"),
        r.get("ingest_backlog_max"),
        f"{fmt(r.get('checkpoints_written'))} / {fmt(r.get('checkpoints_kept'))}",
        f"{fmt(r.get('wal_mb_max'), 1)} / {fmt(r.get('wal_mb_end'), 1)}",
        r.get("wal_segments_deleted"),
        bar_met(r),
    ]


def _series(tl: dict[str, list[Any]], key: str) -> tuple[list[float], list[float]]:
    """(t, value) of the samples where both are numbers."""
    pairs = [(t, v) for t, v in zip(tl.get("t_s") or [], tl.get(key) or [], strict=False)]
    pairs = [(t, v) for t, v in pairs if _num(t) and _num(v)]
    return [t for t, _ in pairs], [v for _, v in pairs]


def plot_soak(rec: Record, path: Path) -> Path | None:
    """The timeline of one soak record (None when it holds no RSS samples)."""
    tl = rec.get("timeline") if isinstance(rec.get("timeline"), dict) else {}
    t, rss = _series(tl, "rss_mb")
    if not rss:
        return None
    plt = _pyplot()
    fig, (ax, ax2, ax3, ax4) = plt.subplots(4, 1, figsize=(8, 10), sharex=True)
    ax.plot(t, rss, label="service RSS", lw=1.5)
    ax.plot(*_series(tl, "rss_hwm_mb"), label="peak RSS so far (VmHWM)", lw=0.8, ls="--")
    for key, name in (("field_bank_mb", "field bank"), ("keyframe_store_mb", "keyframes in RAM")):
        ax.plot(*_series(tl, key), label=name, lw=1.0)
    stop, at_stop = rec.get("map_stopped_growing_s"), rec.get("rss_mb_at_growth_stop")
    for a in (ax, ax2, ax3, ax4):
        if _num(stop):
            a.axvline(stop, color="grey", ls="--", lw=0.8)
    if _num(at_stop):
        ax.axhline(RSS_RATIO_BAR * at_stop, color="red", ls=":", lw=0.8,
                   label=f"{RSS_RATIO_BAR} x RSS when the map stopped growing")  # fmt: skip
    ax.set_ylabel("MiB")
    ax.set_ylim(bottom=0)
    title = f"soak, {fmt(rec.get('seconds'), 0)} s (dashed: the map stops growing)"
    ax.set_title(title, fontsize=9)
    handles = ax2.plot(*_series(tl, "fields"), label="fields", color="C2")
    ax2.set_ylabel("fields")
    right = ax2.twinx()
    handles += right.plot(*_series(tl, "keyframes"), label="keyframes in the map", color="C4")
    handles += right.plot(*_series(tl, "acked"), label="keyframes acknowledged", color="C5", lw=0.8)
    right.set_ylabel("keyframes")
    ax2.legend(handles=handles, fontsize=7, loc="upper left")
    ax3.plot(*_series(tl, "sdf_p99_ms"), label="SDF p99 per window", color="C1")
    ax3.plot(*_series(tl, "sdf_p50_ms"), label="SDF p50 per window", color="C0", lw=0.8)
    ax3.axhline(P99_BAR_MS, color="red", ls=":", lw=0.8, label=f"{P99_BAR_MS:g} ms")
    ax3.set_ylabel(f"ms ({rec.get('points')} points)")
    ax3.set_ylim(bottom=0)
    handles = []
    for key, name in (("wal_mb", "log"), ("checkpoint_mb", "checkpoints"), ("spill_mb", "spill")):
        handles += ax4.plot(*_series(tl, key), label=f"{name} MiB")
    ck = ax4.twinx()
    handles += ck.step(*_series(tl, "checkpoints"), where="post", color="k", lw=0.8,
                       label="checkpoints kept")  # fmt: skip
    ck.set_ylabel("checkpoints kept")
    ck.set_ylim(bottom=0)
    ck.yaxis.get_major_locator().set_params(integer=True)
    ax4.set_ylabel("MiB on disk")
    ax4.set_ylim(bottom=0)
    ax4.set_xlabel("seconds since the load started")
    ax4.legend(handles=handles, fontsize=7, loc="upper left")
    for a in (ax, ax3):
        a.legend(fontsize=7, loc="upper left")
    for a in (ax, ax2, ax3, ax4):
        a.grid(True, alpha=0.3)
    return _save(fig, path)


def section_soak(
    res: dict[str, list[Record]],
    img: Path,
    img_ref: str,
    not_run: str = "_Not run yet: `{command}`._",
) -> list[str]:
    """Markdown lines of the soak section (``img_ref``: how the report links ``img``)."""
    recs = latest_per_config(res.get("soak", []), extra=("target_s", "clients", "ingest_hz"))
    lines = ["## Soak: long runs", ""]
    lines += [
        "8 SDF clients of 1,000 points at full rate and keyframes at a steady rate through a "
        "running service; the camera travels along a long wall for the first 40 % of the run "
        "(the map keeps adding fields), then goes back and forth over it (the map stops "
        "growing, keyframes keep arriving). The service runs with a keyframe RAM cap (spill), "
        "periodic checkpoints (3 kept) and log compaction. Bar: RSS max / RSS when the map "
        f"stopped growing <= {RSS_RATIO_BAR}, no error, no wrong answer, SDF p99 <= "
        f"{P99_BAR_MS:g} ms. Command: `{COMMAND}`.",
        "",
    ]
    if not recs:
        return [*lines, not_run.format(command=COMMAND), ""]
    recs = sorted(recs, key=lambda r: float(r.get("target_s") or r.get("seconds") or 0))
    lines += [*table([_row(r) for r in recs], _HEADER), ""]
    caps = [r.get("service_settings") for r in recs if isinstance(r.get("service_settings"), dict)]
    if caps:
        lines += [f"Service settings of the soak: `{_flat(caps[-1])}`.", ""]
    if plot_soak(_longest(recs), img / "soak_rss.png") is not None:
        lines += [f"![RSS, map size, SDF p99 and disk over the soak]({img_ref}/soak_rss.png)", ""]
    return [*lines, *provenance(recs)]


def _longest(recs: Sequence[Record]) -> Record:
    """The newest of the longest runs."""
    return max(recs, key=lambda r: (float(r.get("seconds") or 0), str(r.get("timestamp", ""))))


def _flat(d: dict[str, Any], prefix: str = "") -> str:
    """``a.b=1, a.c=2`` of nested settings."""
    items = []
    for k, v in d.items():
        if isinstance(v, dict):
            items.append(_flat(v, f"{prefix}{k}."))
        else:
            items.append(f"{prefix}{k}={v}")
    return ", ".join(items)
