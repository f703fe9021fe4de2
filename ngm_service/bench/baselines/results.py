"""Benchmark result records: one JSON list per day and kind under ``benchmarks/results/``.

Every benchmark (the TSDF baseline here, the ``ngm-bench`` subcommands) appends its records with
:func:`append_result`, which stamps each record with the command that produced it, the machine
and a UTC timestamp, so that ``benchmarks/report.py`` can name them in every table.

File layout: ``<results_dir>/<YYYY-MM-DD>-<kind>.json`` holds a JSON list of records (dicts),
oldest first. Writes are atomic (temporary file in the same folder, then ``os.replace``) and
serialised between processes with an advisory lock on the folder, so concurrent benchmarks lose
no record.
"""

from __future__ import annotations

import datetime as _dt
import fcntl
import json
import math
import os
import platform
import re
import shlex
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

DEFAULT_RESULTS_DIR = Path("benchmarks/results")
_KIND_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


def cpu_model() -> str:
    """The CPU model name from ``/proc/cpuinfo`` (or :func:`platform.processor` elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict[str, Any]:
    """Describe this machine: platform, CPU model, CPU count, Python, current 1-min load.

    The load average tells a reader of a timing whether the (shared) machine was busy.
    """
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {
        "platform": platform.platform(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "load_avg_1m": load,
    }


def current_command() -> str:
    """The command line of this process, as a user would type it.

    ``python -m pkg.mod ...`` is rebuilt from the ``__main__`` module's spec; console scripts
    (``ngm-bench ...``) keep their basename.
    """
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    args = sys.argv[1:]
    if spec is not None and spec.name and spec.name != "__main__":
        name = spec.name.removesuffix(".__main__")
        return shlex.join(["python", "-m", name, *args])
    prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else "python"
    return shlex.join([prog, *args])


def _jsonable(obj: Any) -> Any:
    """``json.dump`` default hook: numpy scalars and arrays, paths."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def strict_json(obj: Any) -> Any:
    """``obj`` with NaN and infinite floats replaced by None (strict JSON has neither)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: strict_json(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [strict_json(v) for v in obj]
    return obj


def result_path(
    kind: str, results_dir: Path = DEFAULT_RESULTS_DIR, date: str | None = None
) -> Path:
    """Path of the results file of ``kind`` for ``date`` (``YYYY-MM-DD``, default today, UTC)."""
    if not _KIND_RE.match(kind):
        raise ValueError(f"kind must match {_KIND_RE.pattern}, got {kind!r}")
    day = date or _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d")
    return Path(results_dir) / f"{day}-{kind}.json"


def append_result(
    kind: str, record: dict[str, Any], results_dir: Path = DEFAULT_RESULTS_DIR
) -> Path:
    """Append one record to today's ``<results_dir>/<YYYY-MM-DD>-<kind>.json``.

    The file is created when missing. ``kind``, ``command``, ``machine`` and ``timestamp`` (UTC,
    ISO 8601) are added unless the record already carries them, so a caller may override
    ``command`` (e.g. when a driver script runs many configurations). NaN and infinities are
    written as null, so the files are strict JSON. The input is not mutated.

    Args:
        kind: Result kind, part of the file name (``tsdf``, ``quality``, ``loop``, ...).
        record: JSON-serialisable dict (numpy scalars and arrays are converted).
        results_dir: Folder of the results files.

    Returns:
        The path of the file written.

    Raises:
        ValueError: If ``kind`` is not a plain name or the existing file is not a JSON list.
    """
    path = result_path(kind, results_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    now = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    full = {"kind": kind, **record}
    full.setdefault("command", current_command())
    full.setdefault("machine", machine_info())
    full.setdefault("timestamp", now)
    # Round-trip now so a non-serialisable record fails before the file is touched.
    full = strict_json(json.loads(json.dumps(full, default=_jsonable)))
    dir_fd = os.open(path.parent, os.O_RDONLY)  # flock on the folder: no lock file left behind
    try:
        fcntl.flock(dir_fd, fcntl.LOCK_EX)
        records: list[Any] = []
        if path.exists() and path.stat().st_size > 0:
            records = json.loads(path.read_text(encoding="utf-8"))
            if not isinstance(records, list):
                raise ValueError(f"{path} does not hold a JSON list")
        records.append(full)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(records, f, indent=1)
                f.write("\n")
            os.chmod(tmp, 0o644)  # mkstemp creates 0600
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
    finally:
        os.close(dir_fd)  # releases the lock
    return path


def load_results(results_dir: Path = DEFAULT_RESULTS_DIR) -> dict[str, list[dict[str, Any]]]:
    """Read every ``*.json`` results file, grouped by kind, oldest record first.

    The kind comes from each record's ``kind`` field, else from the file name after the date.
    Unreadable files are skipped (the report must not crash on one bad file).

    Args:
        results_dir: Folder of the results files.

    Returns:
        ``{kind: [record, ...]}`` sorted by ``timestamp``.
    """
    out: dict[str, list[dict[str, Any]]] = {}
    for path in sorted(Path(results_dir).glob("*.json")):
        try:
            records = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            continue
        if not isinstance(records, list):
            continue
        m = re.match(r"^\d{4}-\d{2}-\d{2}-(.+)\.json$", path.name)
        file_kind = m.group(1) if m else path.stem
        for rec in records:
            if isinstance(rec, dict):
                out.setdefault(str(rec.get("kind", file_kind)), []).append(rec)
    for recs in out.values():
        recs.sort(key=lambda r: str(r.get("timestamp", "")))
    return out
