"""k-nearest-field blending of the raw field outputs (the core of every map query).

For a point x with nearest field centres at d_1 <= d_2 <= ...: outside every field
(d_1 >= r) the answer is (1, 1, 1, +1), i.e. white and free space; otherwise
sum_k u_k f_k(x) with u = softmax(-xi d) over the k neighbours (the second one is used even when
d_2 > r, as in the paper); neighbours whose weight falls below ``cfg.skip_weight`` (1e-3) are
dropped and the rest renormalised (saves most second-field evaluations: d_2 - d_1 > ln(1000) / xi).

Evaluation without autograd goes through ``bank.infer_pairs`` (``map.pair_inference``: no
padding of the encoding); the differentiable path (autograd gradients) sorts the (point,
field) pairs by field and pads them into equal-length rows for ``bank.forward``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ngm_service.map import cpu_kernels
from ngm_service.map.neighbours import FieldIndex
from ngm_service.map.pair_inference import prior_coverage, prior_pairs
from ngm_service.queries.config import QueryConfig

SKIP_WEIGHT = 1e-3
"""Default of ``QueryConfig.skip_weight``."""
# (autograd path) Each row costs a copy of its field's tables (L x T x C floats, ~0.5 MB) on top
# of its points, so rows are long; two lengths and a fixed number of rows per call keep the
# number of distinct shapes at two.
_ROW_LENGTHS = (512, 16384)
_ROW_OVERHEAD_POINTS = 4096
_ROWS_PER_CALL = {512: 64, 16384: 8}


@dataclass
class Blended:
    """Blended raw outputs at n points (torch, on the bank's device).

    Attributes:
        s: [n] SDF / tau (+1 outside every field).
        rgb: [n, 3] raw colour (1 outside every field), or None.
        observed: bool [n], false outside every field.
    """

    s: torch.Tensor
    rgb: torch.Tensor | None
    observed: torch.Tensor


@dataclass
class Pairs:
    """(point, field) pairs of a chunk with their blending weights.

    Attributes:
        point: int64 [P] row of the point in the chunk.
        field: int64 [P] field id.
        weight: [P] blending weight (rows of one point sum to 1).
        observed: bool [n] points inside at least one field.
    """

    point: torch.Tensor
    field: torch.Tensor
    weight: torch.Tensor
    observed: torch.Tensor


def skip_distance_m(cfg: QueryConfig) -> float:
    """Distance gap d_k - d_1 beyond which neighbour k gets a weight below the skip weight."""
    return math.log(1.0 / cfg.skip_weight) / cfg.distance_factor


def search_radius_m(bank: Any, cfg: QueryConfig) -> float:
    """Neighbours farther than this get no weight: r + :func:`skip_distance_m`."""
    return float(bank.radius_m) + skip_distance_m(cfg)


def find_pairs(bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig) -> Pairs:
    """Neighbour search and blending weights (no autograd).

    Args:
        bank: The field bank (for ``radius_m`` and the device).
        index: Index of the fields to blend.
        p_W: [n, 3] points, world frame.
        cfg: Query settings.

    Returns:
        The pairs to evaluate.
    """
    radius_m = float(bank.radius_m)
    ids_t, dist_t = index.knn(p_W, cfg.knn, max_distance_m=search_radius_m(bank, cfg))
    ids, dist = ids_t.numpy(), dist_t.numpy()
    observed = dist[:, 0] < radius_m
    with np.errstate(invalid="ignore"):
        gap = np.where(observed[:, None], dist - dist[:, :1], np.inf)
    weight = np.exp(-cfg.distance_factor * gap)  # softmax up to the common factor
    if getattr(bank, "prior", None) is not None:
        weight, observed = _weigh_by_coverage(bank, p_W, ids, weight, observed)
    weight /= np.maximum(weight.sum(1, keepdims=True), 1e-30)
    weight[(weight < cfg.skip_weight) | (ids < 0)] = 0.0
    weight /= np.maximum(weight.sum(1, keepdims=True), 1e-30)
    keep = weight > 0
    point = np.nonzero(keep)[0]
    dev = bank.device
    return Pairs(
        torch.from_numpy(point).to(dev),
        torch.from_numpy(ids[keep]).to(dev),
        torch.from_numpy(weight[keep].astype(np.float32)).to(dev),
        torch.from_numpy(observed).to(dev),
    )


def _weigh_by_coverage(
    bank: Any, p_W: torch.Tensor, ids: np.ndarray, weight: np.ndarray, observed: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Blending weights times each field's prior coverage at the point (a field that has not
    seen a point does not vote there); a point no field has seen is unobserved."""
    rows, cols = np.nonzero((weight > 0) & (ids >= 0) & observed[:, None])
    cov = prior_coverage(
        bank,
        torch.from_numpy(ids[rows, cols]).to(bank.device),
        p_W[torch.from_numpy(rows).to(p_W.device)],
    )
    out = np.zeros_like(weight)
    out[rows, cols] = weight[rows, cols] * cov.cpu().numpy()
    return out, observed & (out.sum(1) > 0)


def _row_length(counts: np.ndarray) -> int:
    """Row length minimising padded points plus a per-row overhead."""
    best, best_cost = _ROW_LENGTHS[0], math.inf
    for n in _ROW_LENGTHS:
        cost = float((-(-counts // n) * (n + _ROW_OVERHEAD_POINTS)).sum())
        if cost < best_cost:
            best, best_cost = n, cost
    return best


def _rows_per_call(n: int, max_points_per_call: int) -> int:
    return max(1, min(_ROWS_PER_CALL.get(n, 8), max_points_per_call // n))


def pair_layout(field: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """Sort pairs by field and cut each field's run into rows of one common length.

    Args:
        field: int64 [P] field id of each pair.

    Returns:
        order: [P] pair indices sorted by field; row, col: [P] slot of sorted pair i;
        row_field: [rows] field of each row; n: the row length.
    """
    small = field.max(initial=0) < np.iinfo(np.int16).max
    order = np.argsort(field.astype(np.int16 if small else np.int32), kind="stable")
    uniq, first, counts = np.unique(field[order], return_index=True, return_counts=True)
    n = _row_length(counts)
    rows_per_field = -(-counts // n)
    row_start = np.cumsum(rows_per_field) - rows_per_field
    rank = np.arange(len(field)) - np.repeat(first, counts)
    row = np.repeat(row_start, counts) + rank // n
    return order, row, rank % n, np.repeat(uniq, rows_per_field), n


def evaluate_pairs(
    fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    field: torch.Tensor,
    p_W: torch.Tensor,
    max_points_per_call: int,
    channels: int = 4,
) -> torch.Tensor:
    """Evaluate f_field(p) for P pairs by sorting by field and padding to equal rows.

    Args:
        fn: ``bank.infer`` or ``bank.forward``: (field_ids [B], p_W [B, N, 3]) -> [B, N, 4].
        field: int64 [P] field id of each pair.
        p_W: [P, 3] point of each pair (may require grad).
        max_points_per_call: Bound of B * N per call (memory).
        channels: Outputs per point of ``fn``.

    Returns:
        [P, channels] raw outputs in pair order.
    """
    if field.shape[0] == 0:
        return p_W.new_zeros((0, channels))
    order, row, col, row_field, n = pair_layout(field.cpu().numpy())
    dev = p_W.device
    row_field_t = torch.from_numpy(row_field).to(dev)
    slot = np.empty(len(order), np.int64)
    slot[order] = row * n + col
    slot_t = torch.from_numpy(slot).to(dev)
    # every call gets exactly `step` rows: few distinct shapes for the bank's compiled path
    step = _rows_per_call(n, max_points_per_call)
    n_rows = -(-len(row_field) // step) * step
    row_field_t = torch.cat([row_field_t, row_field_t[:1].expand(n_rows - len(row_field))])
    buf = p_W.new_zeros((n_rows * n, 3)).index_copy(0, slot_t, p_W).reshape(-1, n, 3)
    outs = [fn(row_field_t[i : i + step], buf[i : i + step]) for i in range(0, n_rows, step)]
    out = outs[0] if len(outs) == 1 else torch.cat(outs)
    return out.reshape(-1, channels)[slot_t]


def blend_pairs(
    n_points: int, pairs: Pairs, vals: torch.Tensor, weight: torch.Tensor, with_color: bool
) -> Blended:
    """Weighted sum of pair outputs per point; +1 (white, free) outside every field."""
    acc = vals.new_zeros((n_points, 4)).index_add(0, pairs.point, vals * weight[:, None])
    outside = ~pairs.observed
    s = torch.where(outside, torch.ones_like(acc[:, 3]), acc[:, 3])
    rgb = None
    if with_color:
        rgb = torch.where(outside[:, None], torch.ones_like(acc[:, :3]), acc[:, :3])
    return Blended(s=s, rgb=rgb, observed=pairs.observed)


def _blend_kernel(
    bank: Any,
    index: FieldIndex,
    p_W: torch.Tensor,
    cfg: QueryConfig,
    with_color: bool,
    prior_only: bool = False,
    coherent: bool = False,
) -> Blended | None:
    """:func:`blend` of one chunk by the numba kernel (``map.cpu_kernels``), None where it
    does not apply (GPU, other encodings, not compiled yet, ``cfg.cpu_kernels`` off)."""
    with_net = not prior_only
    if not cfg.cpu_kernels or not cpu_kernels.applies(bank, p_W.shape[0], with_net, coherent):
        return None  # (before the neighbour search, which the torch path would repeat)
    pts = p_W.numpy()
    ids, dist = index.knn(pts, cfg.knn, max_distance_m=search_radius_m(bank, cfg))
    done = cpu_kernels.blend_points(bank, pts, ids.numpy(), dist.numpy(), cfg, with_net, coherent)
    if done is None:
        return None
    out = torch.from_numpy(done[0])
    return Blended(out[:, 3], out[:, :3] if with_color else None, torch.from_numpy(done[1]))


def blend(
    bank: Any,
    index: FieldIndex,
    p_W: torch.Tensor,
    cfg: QueryConfig,
    with_color: bool = False,
    prior_only: bool = False,
    coherent: bool = False,
) -> Blended:
    """Blended raw outputs at points, without autograd, chunked by ``cfg.chunk_points``.

    Args:
        bank: The field bank.
        index: Index of the fields to blend.
        p_W: [n, 3] float32 points, world frame (any device).
        cfg: Query settings.
        with_color: Also blend the colour.
        prior_only: Blend the fields' priors alone, without their networks (a bank with
            ``prior``; the mesh's surface search).
        coherent: The points are spatially coherent (e.g. mesh vertices, block by block): on
            CPU the numba kernel then serves any number of points (its table reads stay in
            cache: 309k mesh vertices 0.35 s, against 1.0 s on the torch path; for scattered
            points the torch path wins beyond ``cpu_kernels.MAX_POINTS``).

    Returns:
        The blended outputs on the bank's device.
    """
    p_W = p_W.to(bank.device, torch.float32).reshape(-1, 3)
    parts = []
    with torch.no_grad():
        for start in range(0, p_W.shape[0], cfg.chunk_points):
            chunk = p_W[start : start + cfg.chunk_points]
            part = _blend_kernel(bank, index, chunk, cfg, with_color, prior_only, coherent)
            if part is None:
                pairs = find_pairs(bank, index, chunk, cfg)
                if prior_only:
                    vals = prior_pairs(bank, pairs.field, chunk[pairs.point])
                else:
                    vals = bank.infer_pairs(pairs.field, chunk[pairs.point])
                part = blend_pairs(chunk.shape[0], pairs, vals, pairs.weight, with_color)
            parts.append(part)
    if not parts:
        empty = p_W.new_zeros((0,))
        return Blended(empty, p_W.new_zeros((0, 3)) if with_color else None, empty.bool())
    if len(parts) == 1:
        return parts[0]
    return Blended(
        s=torch.cat([b.s for b in parts]),
        rgb=torch.cat([b.rgb for b in parts]) if with_color else None,
        observed=torch.cat([b.observed for b in parts]),
    )
