"""Where compiled kernels are kept across processes, and how long their last warm-up took.

numba keeps its compiled query kernels next to the installed sources by default and torch
inductor under the temp folder: a container, a CI runner or a reboot loses both, and every
start then compiles again (15-40 s of numba and a minute or more of torch on a 2-core CPU).
:func:`use_kernel_cache` points both, and Triton's cache on a card, at folders of the service's
own under the user cache, before either library compiles anything:

``<root>/kernels/numba``, ``<root>/kernels/torchinductor``, ``<root>/kernels/triton``, where
``root`` is the ``cache_dir`` setting, else ``$NGM_CACHE_DIR``, else
``${XDG_CACHE_HOME:-~/.cache}/ngm`` (the folder ``datasets.cache`` keeps renders in). The
usual variables ``NUMBA_CACHE_DIR``, ``TORCHINDUCTOR_CACHE_DIR`` and ``TRITON_CACHE_DIR``, when
set, win over it. ``<root>/kernels/warm_up.json`` records how long the last warm-up of each
profile and device took, from empty caches and from kept ones, so that a warming service can
say how long it has left.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

CACHE_VARIABLES = {
    "numba": "NUMBA_CACHE_DIR",
    "torchinductor": "TORCHINDUCTOR_CACHE_DIR",
    "triton": "TRITON_CACHE_DIR",
}
"""Sub-folder of ``<root>/kernels`` -> the environment variable its library reads."""

_RECORD = "warm_up.json"


@dataclass(frozen=True)
class KernelCache:
    """The compile caches a process uses.

    Attributes:
        root: ``<root>/kernels``: the service's own folder (the warm-up record lives here).
        dirs: Library name -> its cache folder (from the environment where it was set).
        from_env: Library names whose folder came from their own environment variable.
    """

    root: Path
    dirs: dict[str, Path]
    from_env: tuple[str, ...]

    def describe(self) -> str:
        """One line for the log: each library's folder."""
        parts = []
        for name, path in self.dirs.items():
            origin = f" (from {CACHE_VARIABLES[name]})" if name in self.from_env else ""
            parts.append(f"{name} {path}{origin}")
        return "compiled kernels kept in " + (", ".join(parts) or "the libraries' defaults")


def cache_root(cache_dir: Path | str | None = None) -> Path:
    """``<root>/kernels`` for the ``cache_dir`` setting (None: ``$NGM_CACHE_DIR`` or
    ``${XDG_CACHE_HOME:-~/.cache}/ngm``); not created."""
    if cache_dir is None:
        cache_dir = os.environ.get("NGM_CACHE_DIR") or None
    if cache_dir is None:
        xdg = os.environ.get("XDG_CACHE_HOME")
        cache_dir = (Path(xdg) if xdg else Path.home() / ".cache") / "ngm"
    return Path(cache_dir).expanduser() / "kernels"


def use_kernel_cache(cache_dir: Path | str | None = None) -> KernelCache:
    """Point numba, torch inductor and Triton at the kept caches (process-wide; call before
    anything compiles). A variable the user set stays as it is; a folder that cannot be made
    leaves its library at its default (logged by the caller through ``describe``).

    Returns:
        The folders in use.
    """
    root = cache_root(cache_dir)
    dirs: dict[str, Path] = {}
    from_env: list[str] = []
    for name, var in CACHE_VARIABLES.items():
        if os.environ.get(var):
            dirs[name] = Path(os.environ[var])
            from_env.append(name)
            continue
        path = root / name
        try:
            path.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError:
            continue  # read-only home, say: the library's own default still works
        os.environ[var] = str(path)
        dirs[name] = path
    numba = sys.modules.get("numba")
    if numba is not None and "numba" in dirs:  # imported already: it read the variable then
        numba.config.CACHE_DIR = str(dirs["numba"])
    return KernelCache(root, dirs, tuple(from_env))


def kernels_cached(cache_dir: Path | str | None = None) -> bool:
    """Whether numba's and torch inductor's caches (as ``use_kernel_cache`` sets them) hold
    anything yet: a warm-up then loads more than it compiles."""
    root = cache_root(cache_dir)
    for name in ("numba", "torchinductor"):
        path = Path(os.environ.get(CACHE_VARIABLES[name]) or root / name)
        try:
            if not any(path.iterdir()):
                return False
        except OSError:
            return False
    return True


def _read(root: Path) -> dict[str, float]:
    try:
        data = json.loads((root / _RECORD).read_text())
    except (OSError, ValueError):
        return {}
    if not isinstance(data, dict):
        return {}
    return {str(k): float(v) for k, v in data.items() if isinstance(v, int | float) and v >= 0}


def last_warm_up_s(root: Path, key: str) -> float | None:
    """Seconds the last recorded warm-up of ``key`` (e.g. ``"cpu/cpu"``: profile/device) took
    with this cache, or None (never recorded)."""
    return _read(root).get(key)


def record_warm_up(root: Path, key: str, seconds: float) -> None:
    """Record how long the warm-up of ``key`` took (atomically; best effort: a cache that
    cannot be written only loses the estimate)."""
    data = _read(root)
    data[key] = round(float(seconds), 2)
    tmp = None
    try:
        root.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(dir=root, prefix=".warm_up-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=1, sort_keys=True)
        os.replace(tmp, root / _RECORD)
    except OSError:
        if tmp is not None:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
