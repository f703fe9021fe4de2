"""When CPU queries run on the numba kernels of ``map.numba_kernels``, and their inputs.

The kernels serve queries without autograd on a CPU bank with the permutohedral encoding,
once numba is installed and has compiled them (``map.cpu_kernel_build``: ``prepare``,
``ready``, ``loading``, re-exported here). A service (``Mapper`` built with
``kernels_in_background``) answers on the torch path until the kernels are in, then on them
(the two agree to float rounding, not bit for bit), and keyframe fusion runs in torch
meanwhile. Where the kernels do not apply, or after a logged compile failure, callers get None
and use the torch path.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from ngm_service.map import cpu_kernel_build as build
from ngm_service.map.cpu_kernel_build import (  # noqa: F401  (part of this module's API)
    _no_prior,
    available,
    loading,
    prepare,
    ready,
)

logger = logging.getLogger(__name__)

BRUTE_FORCE_MAX_FIELDS = 1024
"""Exhaustive nearest-field search up to this many fields, the kd-tree beyond (measured on
the 2-core CPU, 1,000 points: 60 fields 0.09 vs 0.56 ms, 500 fields 0.37 vs 0.84 ms, crossing
near 1,700)."""


MAX_POINTS = 8192
"""Largest query chunk for the blend kernel. Scalar per point, it wins by its lack of fixed
cost, but the compiled, vectorised torch path has the higher throughput. Measured (2-core CPU,
12 levels, 60 fields, a new point set per query), kernel vs torch path: 1 point 0.25 vs 2.0 ms,
1,000 points 2.3 vs 4.0, 4,000 points 8.2 vs 10.9, 8,000 points 15.9 vs 17.7; at 100,000
points 241 vs 167 ms. 8,192 (below the crossing, which the map moves) covers eight coalesced
1,000-point queries."""


def _arg(a: np.ndarray, dtype: type) -> np.ndarray:
    """``a`` as the compiled signature wants it: C-contiguous, writeable, of ``dtype``."""
    return np.require(a, dtype, ["C", "W"])


def run_kernel(what: str, kernel: Any, *args: Any) -> bool:
    """Run a kernel on the caller's thread count; False (logged once) if it refused."""
    import numba
    import torch

    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
    try:
        kernel(*args)
    except Exception as exc:  # unexpected types: never stall or fail a query on this
        if what not in build._STATE.warned:
            build._STATE.warned.add(what)
            logger.warning("numba %s failed, using the torch path: %s", what, exc)
        return False
    return True


def prior_sample(
    prior: Any, field: Any, u: Any, with_color: bool = True, valid: Any = None
) -> tuple | None:
    """``FieldPrior.sample`` of CPU tensors without autograd by the numba kernel: ``(s [P],
    rgb [P, 3], coverage [P])`` float32 tensors, or None where the torch path serves (not
    compiled, loading, or inputs it must not read). ``with_color=False`` leaves the colour
    at ``NO_DATA_RGB`` (an SDF query reads none); ``valid`` (bool ``[P]``): only those pairs
    are read, the others have no data."""
    import torch

    nk = ready()
    if nk is None or u.requires_grad or u.device.type != "cpu" or field.device.type != "cpu":
        return None
    from ngm_service.map import numba_prior as npk

    P = int(field.shape[0])
    f = _arg(field.numpy(), np.int64).reshape(-1)
    pts = _arg(u.detach().numpy(), np.float32).reshape(-1, 3)
    if pts.shape[0] != P or (P and not 0 <= f.min() <= f.max() < prior.capacity):
        return None  # the kernel reads without bounds checks
    if valid is not None:
        f = np.where(valid.numpy().reshape(-1), f, -1)
    s, col, cov = np.empty(P, np.float32), np.empty((P, 3), np.float32), np.empty(P, np.float32)
    color = bool(prior.color and with_color)
    pg = prior.kernel_arrays(color)
    if not run_kernel("prior sample", npk.prior_sample, f, pts, prior.n, pg, color, s, col, cov):
        return None
    return torch.from_numpy(s), torch.from_numpy(col), torch.from_numpy(cov)


def knn(
    p_W: np.ndarray, centers_W: np.ndarray, k: int, max_distance_m: float
) -> tuple[np.ndarray, np.ndarray] | None:
    """Exhaustive k nearest centres (rows of ``centers_W``), or None where the kd-tree serves.

    Returns:
        ``(rows int64 [N, k] or -1, dist_m float32 [N, k] or inf)``; centres at
        ``max_distance_m`` or farther, and every neighbour of a non-finite point, are missing.
    """
    if k < 1 or not 0 < len(centers_W) <= BRUTE_FORCE_MAX_FIELDS:
        return None
    nk = ready()
    if nk is None:
        return None
    pts = _arg(p_W, np.float32).reshape(-1, 3)
    rows = np.empty((pts.shape[0], k), np.int64)
    dist = np.empty((pts.shape[0], k), np.float32)
    bound = max(0.0, min(float(max_distance_m), np.sqrt(np.finfo(np.float64).max)))
    centers = _arg(centers_W, np.float64)
    if not run_kernel("nearest-field search", nk.knn_brute, pts, centers, bound, rows, dist):
        return None
    return rows, dist


def applies(bank: Any, n_points: int, with_net: bool = True, coherent: bool = False) -> bool:
    """Whether :func:`blend_points` evaluates ``n_points`` points of this bank: compiled, at
    most ``MAX_POINTS`` points (any number for the prior alone, which has no faster path, or for
    spatially coherent points), a CPU bank with the permutohedral encoding."""
    from ngm_service.map.encoding_permuto import PermutohedralEncoding

    if (with_net and not coherent and n_points > MAX_POINTS) or ready() is None:
        return False
    if not with_net and getattr(bank, "prior", None) is None:
        return False
    # anything else that answers ``infer_pairs`` (e.g. an analytic stand-in) has no tables
    encoding = getattr(bank, "encoding", None)
    return bank.device.type == "cpu" and isinstance(encoding, PermutohedralEncoding)


def blend_points(
    bank: Any,
    p_W: np.ndarray,
    ids: np.ndarray,
    dist: np.ndarray,
    cfg: Any,
    with_net: bool = True,
    coherent: bool = False,
    with_color: bool = True,
) -> tuple[np.ndarray, np.ndarray] | None:
    """Blended raw ``(r, g, b, s)`` and the observed mask at points, or None where the torch
    path serves (not :func:`applies`, or inputs the kernel must not read). Without
    ``with_color`` the prior's colour is not read (the colour out is then meaningless).

    Args:
        bank: The field bank.
        p_W: float32 ``[N, 3]`` points, world frame.
        ids, dist: ``[N, k]`` nearest fields of each point (``FieldIndex.knn``).
        cfg: ``QueryConfig`` (distance factor and skip weight).
        with_net: False blends the prior alone (``map.prior``).
        coherent: Spatially coherent points (any number, see :func:`applies`).
    """
    n = p_W.shape[0]
    if not applies(bank, n, with_net, coherent):
        return None
    nk = ready()
    ids, dist = _arg(ids, np.int64), _arg(dist, np.float32)
    if ids.ndim != 2 or ids.shape[1] < 1 or ids.shape != dist.shape:
        return None
    if p_W.shape != (n, 3):
        return None
    # the kernel reads without bounds checks: ids of another bank state (e.g. a stale index)
    # go to the torch path, which raises
    if ids.shape[0] != n or (ids.size and not -1 <= ids.min() <= ids.max() < _slots(bank)):
        return None
    out, observed = np.empty((n, 4), np.float32), np.empty(n, np.bool_)
    scalars = (
        np.float32(bank.radius_m), np.float32(0.5 / bank.radius_m),
        np.float32(cfg.distance_factor), np.float32(cfg.skip_weight),
        int(bank.encoding.table_size), _primes(bank),
    )  # fmt: skip
    prior = _prior_arrays(bank, with_net, with_color)
    arrays = (*_bank_arrays(bank), _residual(bank))
    args = (_arg(p_W, np.float32), ids, dist, *arrays, *scalars, *prior)
    if not run_kernel("query kernel", nk.permuto_blend, *args, out, observed):
        return None
    return out, observed


def _prior_arrays(bank: Any, with_net: bool = True, with_color: bool = True) -> tuple[Any, ...]:
    """Flat zero-copy views of the bank's prior grids (``map.prior``) for the query kernel
    (its colour only ``with_color``: an SDF query does not read it)."""
    prior = getattr(bank, "prior", None)
    if prior is None:
        return _no_prior()
    color = bool(prior.color and with_color)
    return prior.kernel_arrays(color), int(prior.n), True, color, with_net


def _residual(bank: Any) -> np.ndarray:
    """uint8 ``[cap]``: fields whose network the kernel evaluates. With the prior a field's
    output layer starts at zero, so until its first step its residual is zero (at the end of
    a live stream, a third of the fields or more) and is skipped; without it, all."""
    if getattr(bank, "prior", None) is None:
        return np.ones(int(bank.T_W_F.shape[0]), np.uint8)
    return (bank.iterations > 0).numpy().astype(np.uint8)


def _slots(bank: Any) -> int:
    """Rows that every per-slot array the kernel reads has."""
    tensors = [
        bank.T_W_F, bank.shift, bank.iterations,
        *(bank.params[k] for k in ("table", "w1", "b1", "w2", "b2")),
    ]  # fmt: skip
    prior = getattr(bank, "prior", None)
    if prior is not None:
        tensors.append(prior.bricks.table)
    return min(int(t.shape[0]) for t in tensors)


def _primes(bank: Any) -> np.ndarray:
    return np.asarray(bank.encoding._primes, np.int64)


def _bank_arrays(bank: Any) -> tuple[np.ndarray, ...]:
    """Zero-copy numpy views of what the kernel reads (the tensors are contiguous on CPU)."""
    p = bank.params
    views = [t.detach().numpy() for t in (bank.T_W_F, bank.shift, bank.encoding._sf)]
    views.append(p["table"].detach().numpy().reshape(-1))
    views += [p[k].detach().numpy() for k in ("w1", "b1", "w2", "b2")]
    return tuple(np.ascontiguousarray(v, np.float32) for v in views)
