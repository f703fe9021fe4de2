"""What a soak samples every few seconds, and the summary of those samples.

Each sample holds the service's resident memory (``/proc/<pid>/status`` of a service the soak
started, else ``StatusReply.memory["rss"]``), the map's size and memory from ``status``, the
SDF latencies of the window since the previous sample, and what the data dir holds on disk:
checkpoints (``checkpoints/ckpt-<seq>.ngmc``), log segments (``wal/wal-<n>.log``) and spilled
keyframes (``spill/``). The files are read directly (the layout of docs/storage.md): the
transport layer does not import the storage package.
"""

from __future__ import annotations

import itertools
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ngm_client import NgmError

_MIB = float(1 << 20)
_CKPT = re.compile(r"^ckpt-(\d{6,})\.ngmc$")
_WAL = re.compile(r"^wal-(\d{6,})\.log$")


def proc_memory_mb(pid: int, key: str = "VmRSS") -> float | None:
    """``key`` (``VmRSS``: resident now, ``VmHWM``: peak) of process ``pid`` in MiB, or None."""
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith(key + ":"):
                    return round(int(line.split()[1]) / 1024.0, 1)
    except (OSError, ValueError, IndexError):
        pass
    return None


def _files(folder: Path, pattern: re.Pattern[str]) -> dict[str, int]:
    """Name -> size of the files of ``folder`` whose name matches (files may vanish meanwhile)."""
    out: dict[str, int] = {}
    try:
        entries = list(folder.iterdir())
    except OSError:
        return out
    for p in entries:
        if pattern.match(p.name):
            try:
                out[p.name] = p.stat().st_size
            except OSError:
                continue
    return out


def _tree_bytes(folder: Path) -> int:
    total = 0
    for p in folder.rglob("*") if folder.is_dir() else ():
        try:
            total += p.stat().st_size if p.is_file() else 0
        except OSError:
            continue
    return total


def data_dir_usage(data_dir: Path) -> dict[str, Any]:
    """Checkpoints (count, newest sequence number, MiB), log segments (names, MiB) and spilled
    keyframes (MiB) under ``data_dir``."""
    ckpt = _files(data_dir / "checkpoints", _CKPT)
    wal = _files(data_dir / "wal", _WAL)
    seqs = [int(m.group(1)) for name in ckpt if (m := _CKPT.match(name))]
    return {
        "checkpoints": len(ckpt),
        "checkpoint_seq": max(seqs, default=0),
        "checkpoint_mb": round(sum(ckpt.values()) / _MIB, 2),
        "wal_segments": sorted(wal),
        "wal_mb": round(sum(wal.values()) / _MIB, 2),
        "spill_mb": round(_tree_bytes(data_dir / "spill") / _MIB, 2),
    }


def _pct(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)), 2) if values else None


class Sampler(threading.Thread):
    """Takes a sample every ``every_s`` until :meth:`finish` (one at start, one at the end).

    Args:
        status: Returns the service's ``StatusReply`` (may raise ``NgmError``).
        take_window: Returns (SDF latencies in ms, BUSY answers) since the last call (and
            clears them), and the keyframes acknowledged so far.
        every_s: Seconds between samples.
        pid: Process id of the service, when this machine runs it (RSS from ``/proc``).
        data_dir: The service's data dir, when readable here.
        progress: Called with a one-line summary of about one sample a minute, or None.
    """

    def __init__(
        self,
        status: Callable[[], Any],
        take_window: Callable[[], tuple[list[float], int, int]],
        every_s: float,
        pid: int | None = None,
        data_dir: Path | None = None,
        progress: Callable[[str], None] | None = None,
    ) -> None:
        super().__init__(name="soak-sampler", daemon=True)
        self._status, self._take, self._progress = status, take_window, progress
        self.every_s, self.pid, self.data_dir = every_s, pid, data_dir
        self.samples: list[dict[str, Any]] = []
        self.errors: Counter[str] = Counter()
        self.wal_seen: set[str] = set()
        self._stop_evt = threading.Event()
        self._t0 = time.monotonic()

    def run(self) -> None:
        self._t0 = time.monotonic()
        self.sample()
        while not self._stop_evt.wait(max(0.0, self._next_due() - time.monotonic())):
            self.sample()

    def _next_due(self) -> float:
        return self._t0 + len(self.samples) * self.every_s

    def finish(self) -> None:
        """Stop sampling and take the last sample."""
        self._stop_evt.set()
        self.join(60.0)
        self.sample()

    def sample(self) -> None:
        """Take one sample now."""
        lat, busy, acked = self._take()
        s: dict[str, Any] = {"t_s": round(time.monotonic() - self._t0, 2), "queries": len(lat)}
        s |= {"sdf_p50_ms": _pct(lat, 50), "sdf_p99_ms": _pct(lat, 99), "busy": busy}
        st = None
        try:
            st = self._status()
        except NgmError as exc:
            self.errors[f"status:{type(exc).__name__}"] += 1
        mem = dict(st.memory) if st is not None else {}
        rss = proc_memory_mb(self.pid) if self.pid is not None else mem.get("rss")
        s["rss_mb"] = None if rss is None else round(float(rss), 1)
        if self.pid is not None:  # the peak so far: what happened between samples
            s["rss_hwm_mb"] = proc_memory_mb(self.pid, "VmHWM")
        for key in ("fields", "keyframes", "iterations"):
            s[key] = getattr(st, key, None)
        s["acked"] = acked  # acknowledged keyframes - status keyframes: the ingest backlog
        s["ingest_queue"] = None if st is None else st.queue_depth.get("ingest")
        for key in ("field_bank", "keyframe_store", "keyframe_spill"):
            s[f"{key}_mb"] = None if key not in mem else round(float(mem[key]), 2)
        if self.data_dir is not None:
            disk = data_dir_usage(self.data_dir)
            self.wal_seen.update(disk["wal_segments"])
            s |= disk | {"wal_segments": len(disk["wal_segments"])}
        self.samples.append(s)
        every = max(1, round(60 / self.every_s))
        if self._progress is not None and (len(self.samples) - 1) % every == 0:
            self._progress(_line(s))

    def timeline(self) -> dict[str, list[Any]]:
        """The samples as columns (``t_s``, ``rss_mb``, ``fields``, ``wal_mb``, ...)."""
        keys = dict.fromkeys(k for s in self.samples for k in s)
        return {k: [s.get(k) for s in self.samples] for k in keys}

    def summary(self) -> dict[str, Any]:
        """Memory, map growth, checkpoint and log figures of the samples."""
        out = summarise(self.samples)
        if self.data_dir is not None and self.samples:
            present = set(data_dir_usage(self.data_dir)["wal_segments"])
            out["wal_segments_deleted"] = len(self.wal_seen - present)
        return out


def _line(s: dict[str, Any]) -> str:
    """One progress line of a sample."""
    text = f"t={s['t_s']:.0f}s rss={s['rss_mb']} MiB fields={s['fields']}"
    text += f" keyframes={s['keyframes']} (acked {s['acked']}) sdf p99={s['sdf_p99_ms']} ms"
    if "wal_mb" in s:
        text += f" checkpoints={s['checkpoints']} (newest {s['checkpoint_seq']})"
        text += f" log={s['wal_mb']} MiB"
    return text


def growth_stop_index(fields: list[int | None]) -> int | None:
    """Index of the sample at which the field count reached its last value (the last rise)."""
    known = [(i, f) for i, f in enumerate(fields) if f is not None]
    if not known:
        return None
    stop = known[0][0]
    for (_, prev), (i, f) in itertools.pairwise(known):
        if f > prev:
            stop = i
    return stop


def summarise(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """RSS start / max / end, RSS after the map stopped growing, checkpoints and log on disk.

    ``rss_max_over_start_after_growth`` is the largest RSS from the sample at which the field
    count last rose to the end, over the RSS of that sample; None when fewer than two samples
    follow it (the map grew until the end: nothing to judge).
    """
    col = {k: [s.get(k) for s in samples] for k in dict.fromkeys(k for s in samples for k in s)}
    rss = [r for r in col.get("rss_mb", []) if r is not None]
    out: dict[str, Any] = {
        "samples": len(samples),
        "rss_mb_start": rss[0] if rss else None,
        "rss_mb_max": max(rss, default=None),
        "rss_mb_end": rss[-1] if rss else None,
    }
    stop = growth_stop_index(col.get("fields", []))
    after = [r for r in col.get("rss_mb", [])[stop:] if r is not None] if stop is not None else []
    judged = stop is not None and len(samples) - 1 - stop >= 2 and after
    out["map_stopped_growing_s"] = samples[stop]["t_s"] if stop is not None else None
    out["rss_mb_at_growth_stop"] = after[0] if after else None
    out["rss_mb_max_after_growth"] = max(after) if after else None
    out["rss_max_over_start_after_growth"] = (
        round(max(after) / after[0], 3) if judged and after[0] else None
    )
    hwm = [v for v in col.get("rss_hwm_mb", []) if v is not None]
    out["rss_peak_mb"] = max(hwm, default=None)
    out["rss_peak_over_start_after_growth"] = (  # an upper bound: the peak of the whole run
        round(max(hwm) / after[0], 3) if judged and after[0] and hwm else None
    )
    for key in ("fields", "keyframes", "field_bank_mb", "keyframe_store_mb", "keyframe_spill_mb"):
        vals = [v for v in col.get(key, []) if v is not None]
        out[f"{key}_end"] = vals[-1] if vals else None
    lag = [a - k for a, k in zip(col.get("acked", []), col.get("keyframes", []), strict=True)
           if a is not None and k is not None]  # fmt: skip
    out["ingest_backlog_max"] = max(lag, default=None)
    out["keyframe_store_mb_max"] = max(
        (v for v in col.get("keyframe_store_mb", []) if v is not None), default=None
    )
    p99 = [v for v in col.get("sdf_p99_ms", []) if v is not None]
    out["sdf_p99_ms_window_max"] = max(p99, default=None)
    if "wal_mb" in col:
        out["checkpoints_written"] = max(col["checkpoint_seq"], default=0)
        out["checkpoints_kept"] = col["checkpoints"][-1]
        out["checkpoints_kept_max"] = max(col["checkpoints"], default=0)
        out["checkpoint_mb_max"] = max(col["checkpoint_mb"], default=0.0)
        out["wal_mb_max"] = max(col["wal_mb"], default=0.0)
        out["wal_mb_end"] = col["wal_mb"][-1]
        out["spill_mb_end"] = col["spill_mb"][-1]
    return out
