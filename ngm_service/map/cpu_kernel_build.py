"""Compiling (or loading from numba's cache) the numba kernels of ``map.cpu_kernels``, once
per process: 15-40 s the first time on a 2-core CPU (and in a fresh container without a kept
cache, ``core.compile_cache``), then 0.7-2.5 s per process to load numba's cache. ``prepare``
does it in the calling thread, or with ``background`` in a thread of its own (:func:`loading`
meanwhile). After the compile no other signature may compile: a call with unexpected types
raises instead of stalling a query for seconds, and the caller falls back.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from types import ModuleType
from typing import Any

import numpy as np

logger = logging.getLogger("ngm_service.map.cpu_kernels")  # the operators' familiar name


class _State:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.module: ModuleType | None = None  # set once compiled
        self.failed = False
        self.warned: set[str] = set()
        self.thread: threading.Thread | None = None  # a background load, once started


_STATE = _State()


def available() -> bool:
    """Whether numba is installed (the kernels can be compiled)."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


def prepare(background: bool = False) -> ModuleType | None:
    """Compile (or load from numba's cache) the kernels, once per process; concurrent callers
    wait for the one compile (a background one included).

    Args:
        background: Start the compile in a thread of its own and return at once.

    Returns:
        The kernel module, or None (numba not installed, the compile failed: logged, or it
        runs in the background still).
    """
    if background:
        with _STATE.lock:
            if _STATE.module is None and not _STATE.failed and _STATE.thread is None:
                # not niced: numba's worker threads start from it and would inherit that
                name = "ngm-numba-compile"
                _STATE.thread = threading.Thread(target=_background, daemon=True, name=name)
                _STATE.thread.start()
        return _STATE.module
    with _STATE.lock:
        if _STATE.module is None and not _STATE.failed and available():
            _compile()
    return _STATE.module


def _background() -> None:
    """The background compile: in a child process first, then load its cache here.

    numba compiles with the GIL held (LLVM's passes run in C without releasing it), for a
    minute and more on a 2-core CPU: every other thread of the service (ingest, training,
    queries) starved meanwhile, and a first start's lockstep acks timed out. The child
    compiles into the same numba cache; loading it here holds the GIL for a second or two. If
    the child fails, this process compiles as before."""
    import subprocess
    import sys

    t0 = time.perf_counter()
    code = "from ngm_service.map.cpu_kernel_build import prepare; prepare()"
    try:
        subprocess.run(
            [sys.executable, "-c", code], check=False, timeout=900,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        logger.info("numba kernels compiled in a child process in %.1f s", time.perf_counter() - t0)
    except (OSError, subprocess.SubprocessError) as exc:
        logger.info("compiling the numba kernels here (child process: %s)", exc)
    prepare()


def loading() -> bool:
    """True while a background compile started by ``prepare(background=True)`` runs."""
    thread = _STATE.thread
    return thread is not None and thread.is_alive()


def ready() -> ModuleType | None:
    """The compiled kernel module, or None (not installed, not prepared, or failed)."""
    return _STATE.module


def _compile() -> None:
    try:
        import numba

        if not os.environ.get("NUMBA_THREADING_LAYER"):
            # several engines in one process (tests, benchmarks) may run kernels at once: a
            # layer that allows it (omp or tbb; numba's own workqueue would abort the process)
            numba.config.THREADING_LAYER = "threadsafe"
        from ngm_service.map import numba_kernels as nk

        t0 = time.perf_counter()
        logger.info("loading or compiling the numba query kernels (15-60 s the first time)")
        from ngm_service.map import numba_prior as npk
        from ngm_service.map import numba_surface as nsf

        _run_tiny_fusion(npk)
        _run_tiny(nk)
        _run_tiny_prior(npk, nsf)
        kernels = (
            nk.permuto_blend, nk.knn_brute, npk.fuse, npk.prior_volumes, npk.prior_gradient,
            npk.prior_sample, npk.depth_tiles, nsf.mark_surface_cells,
        )  # fmt: skip
        for kernel in kernels:
            kernel.disable_compile()  # other signatures raise instead of compiling
        _STATE.module = nk
        logger.info(
            "numba query kernels ready in %.1f s (threading layer %s)",
            time.perf_counter() - t0,
            numba.threading_layer(),
        )
    except Exception as exc:  # numba problems must never break queries
        _STATE.failed = True
        logger.warning("numba query kernels unavailable, using the torch path: %s", exc)


def _run_tiny(nk: ModuleType) -> None:
    """Compile both kernels for the exact argument types the callers pass."""
    L, C, T, H, cap = 2, 2, 16, 4, 1
    f32 = np.float32
    p_W = np.zeros((1, 3), f32)
    ids, dist = np.zeros((1, 2), np.int64), np.zeros((1, 2), f32)
    nk.knn_brute(p_W, np.zeros((cap, 3)), 1.0, ids, dist)
    T_W_F = np.eye(4, dtype=f32)[None]
    nk.permuto_blend(
        p_W, ids, dist, T_W_F, np.zeros((cap, L, 3), f32), np.ones((L, 3), f32),
        np.zeros(cap * C * L * T, f32), np.zeros((cap, H, L * C), f32), np.zeros((cap, H), f32),
        np.zeros((cap, 4, H), f32), np.zeros((cap, 4), f32), np.ones(cap, np.uint8),
        f32(1.0), f32(0.5), f32(10.0),
        f32(1e-3), T, np.array([1, 2, 3], np.int64), *_no_prior(), np.zeros((1, 4), f32),
        np.zeros(1, np.bool_),
    )  # fmt: skip


def _run_tiny_fusion(npk: ModuleType) -> None:
    """Compile the depth fusion kernels for the types ``prior_fusion`` passes."""
    f32, u8, n = np.float32, np.uint8, 2
    z64, z8 = np.zeros(1, np.int64), np.zeros(1, u8)
    npk.fuse(
        _tiny_grids(), z64, z64, np.zeros(0, u8), np.zeros((1, 3, 4), f32), np.ones(4, f32),
        np.zeros((1, 1), f32), np.zeros((1, 1, 3), u8), np.zeros((1, 1, 2), f32), 8, n,
        f32(1.0), f32(0.5), f32(0.1), f32(0.1), f32(1.0), 8, True, z64.copy(), z8.copy(),
        z8.copy(), np.zeros(1, np.uint64),
    )  # fmt: skip
    npk.depth_tiles(np.zeros((1, 1), f32), f32(0.1), f32(10.0), 8, np.zeros((1, 1, 2), f32))


def _run_tiny_prior(npk: ModuleType, nsf: ModuleType) -> None:
    """Compile the prior's read kernels (``map.numba_prior``, ``map.numba_surface``) for the
    types their callers pass."""
    f32, u8, n = np.float32, np.uint8, 2
    pg, z64 = _tiny_grids(), np.zeros(1, np.int64)
    T_W_F = np.eye(4, dtype=f32)[None]
    npk.prior_volumes(
        np.zeros((1, 3), np.int64), 1, 0.5, np.zeros((1, 2), np.int64), np.zeros((1, 3)), T_W_F,
        f32(1.0), 1.5, f32(0.5), f32(10.0), f32(1e-3), f32(0.1), pg, n,
        np.ones((1, 1, 1, 1), u8), 1, np.zeros((1, 2, 2, 2), f32),
    )  # fmt: skip
    nsf.mark_surface_cells(
        pg, z64, np.eye(4)[None], n, 1.0, 0.5, 100, 0.1, 0.5, np.zeros(3, np.int64),
        np.ones(3, np.int64), np.zeros(1, u8),
    )  # fmt: skip
    npk.prior_gradient(
        np.zeros((1, 3), f32), np.zeros((1, 2), np.int64), np.zeros((1, 2), f32), T_W_F,
        f32(0.5), f32(10.0), f32(1e-3), f32(1e-3), pg, n, np.zeros((1, 3), f32),
    )  # fmt: skip
    npk.prior_sample(
        z64, np.zeros((1, 3), f32), n, pg, True, np.zeros(1, f32), np.zeros((1, 3), f32),
        np.zeros(1, f32),
    )  # fmt: skip


def _tiny_grids() -> tuple[Any, ...]:
    """Prior grids of one slot of one brick, never observed (``BrickPools.kernel_arrays``)."""
    u8 = np.uint8
    return (
        np.full(1, -1, np.int32), np.zeros(64, np.int16), np.zeros(64, u8),
        np.zeros(192, u8), np.zeros(64, u8), np.zeros(64, u8), 1,
    )  # fmt: skip


def _no_prior() -> tuple[Any, ...]:
    """Prior arguments of the query kernel for a bank without prior."""
    return _tiny_grids(), 2, False, False, True
