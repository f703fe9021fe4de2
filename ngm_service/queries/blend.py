"""k-nearest-field blending of the raw field outputs (the core of every map query).

For a point x with nearest field centres at d_1 <= d_2 <= ...: outside every field
(d_1 >= r) the answer is (1, 1, 1, +1), i.e. white and free space; otherwise
sum_k u_k f_k(x) with u = softmax(-xi d) over the k neighbours (the second one is used even when
d_2 > r, as in the paper); neighbours whose weight falls below ``cfg.skip_weight`` (1e-3) are
dropped and the rest renormalised (saves most second-field evaluations: d_2 - d_1 > ln(1000) / xi).

Evaluation without autograd goes through ``bank.infer_pairs`` (``map.pair_inference``: no
padding of the encoding); banks without it (test stand-ins) sort the (point, field) pairs by
field and pad them into equal-length rows for ``bank.forward`` (:func:`evaluate_pairs`).

The torch path keeps a chunk on the bank's device (issue 17): neighbour search, weights and
row layouts have shapes the host knows, so nothing waits for the device until the answer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from ngm_service.core.transfer import upload
from ngm_service.map import cpu_kernels
from ngm_service.map.neighbours import FieldIndex
from ngm_service.map.pair_inference import (
    max_rows,
    prior_pairs,
    prior_values,
    row_layout,
    row_length,
)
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

    On the device path every point keeps its k neighbour pairs (a shape the host knows);
    dropped ones are padding of weight 0 evaluated at their field's centre, sorted last.

    Attributes:
        point: int64 [P] row of the point in the chunk.
        field: int64 [P] field id (an indexed field, also for padding).
        weight: [P] blending weight (rows of one point sum to 1; 0 for padding).
        observed: bool [n] points inside at least one field.
        p_W: [P, 3] where to evaluate each pair: its point, or its field's centre for padding.
        kept: bool [P] the pair is not padding.
        prior: [P, 4] the prior's ``(r, g, b, s)`` of each pair, read with its coverage for
            the weights (a bank with a prior; the network's residual is added to it), or None.
    """

    point: torch.Tensor
    field: torch.Tensor
    weight: torch.Tensor
    observed: torch.Tensor
    p_W: torch.Tensor
    kept: torch.Tensor
    prior: torch.Tensor | None = None


def skip_distance_m(cfg: QueryConfig) -> float:
    """Distance gap d_k - d_1 beyond which neighbour k gets a weight below the skip weight."""
    return math.log(1.0 / cfg.skip_weight) / cfg.distance_factor


def search_radius_m(bank: Any, cfg: QueryConfig) -> float:
    """Neighbours farther than this get no weight: r + :func:`skip_distance_m`."""
    return float(bank.radius_m) + skip_distance_m(cfg)


def find_pairs(
    bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig, with_color: bool = True
) -> Pairs:
    """Neighbour search and blending weights (no autograd), on the points' device.

    Nothing is read back where the device is not in :data:`COUNT_PAIRS_ON`: the pairs keep
    the fixed shape ``[n * k]`` with the dropped ones as padding. On CPU, where reading is
    free, the kept pairs are counted and the padding cut off (fewer evaluations).

    Args:
        bank: The field bank (for ``radius_m`` and the device).
        index: Index of the fields to blend.
        p_W: [n, 3] points, world frame, on the bank's device.
        cfg: Query settings.
        with_color: The prior's colour is wanted too (else it is not read).

    Returns:
        The pairs to evaluate.
    """
    k = cfg.knn
    if len(index) == 0:
        return _no_pairs(p_W)
    ids, dist = index.knn_tensor(p_W, k, max_distance_m=search_radius_m(bank, cfg))
    observed = dist[:, 0] < float(bank.radius_m)
    gap = torch.where(observed[:, None], dist - dist[:, :1], torch.inf)
    weight = torch.exp(-cfg.distance_factor * gap)  # softmax up to the common factor
    fill, fill_W = index.first_field()
    prior = None
    if getattr(bank, "prior", None) is not None:
        weight, observed, prior = _weigh_by_coverage(
            bank, p_W, ids, weight, observed, fill, with_color
        )
    weight = weight / weight.sum(1, keepdim=True).clamp_min(1e-30)
    weight = torch.where((weight < cfg.skip_weight) | (ids < 0), 0.0, weight)
    weight = (weight / weight.sum(1, keepdim=True).clamp_min(1e-30)).reshape(-1)
    keep = weight > 0
    order = _kept_first(keep)
    if p_W.device.type in COUNT_PAIRS_ON:
        order = order[: int(keep.sum())]
    kept = keep[order]
    field = torch.where(kept, ids.reshape(-1)[order], fill)
    point = order // k
    pair_W = torch.where(kept[:, None], p_W[point], fill_W)
    pair_prior = None if prior is None else prior.index_select(0, order)
    return Pairs(point, field, weight[order], observed, pair_W, kept, pair_prior)


COUNT_PAIRS_ON = frozenset({"cpu"})
"""Device types on which :func:`find_pairs` reads the kept-pair count back to evaluate only
the kept pairs (on CPU that read is free and saves ~15 % of the evaluations); elsewhere the
padding is evaluated and weighed zero, so that a chunk never waits for the device."""


def _kept_first(keep: torch.Tensor) -> torch.Tensor:
    """Indices of the kept pairs, in order, then of the others (a stable partition without
    a sort)."""
    i = torch.arange(keep.shape[0], device=keep.device)
    before = torch.cumsum(keep, 0)  # kept pairs up to and including i
    pos = torch.where(keep, before - 1, before[-1:] + i - before)
    return torch.empty_like(i).index_copy_(0, pos, i)


def _no_pairs(p_W: torch.Tensor) -> Pairs:
    none = torch.zeros(0, dtype=torch.long, device=p_W.device)
    observed = torch.zeros(p_W.shape[0], dtype=torch.bool, device=p_W.device)
    return Pairs(none, none, p_W.new_zeros(0), observed, p_W.new_zeros((0, 3)), none.bool())


def _weigh_by_coverage(
    bank: Any,
    p_W: torch.Tensor,
    ids: torch.Tensor,
    weight: torch.Tensor,
    observed: torch.Tensor,
    fill: torch.Tensor,
    with_color: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Blending weights times each field's prior coverage at the point (a field that has not
    seen a point does not vote there); a point no field has seen is unobserved. Every
    neighbour is sampled (a fixed shape); those without weight under a valid field id. The
    same read gives the prior's values ``[n * k, 4]`` (``(r, g, b, s)``), which the network's
    residual is added to: the prior is read once per pair."""
    n, k = ids.shape
    use = (weight > 0) & (ids >= 0) & observed[:, None]
    field = torch.where(use, ids, fill).reshape(-1)
    pts = p_W[:, None, :].expand(n, k, 3).reshape(-1, 3)
    prior, cov = prior_values(bank, field, pts, with_color, use.reshape(-1))
    out = torch.where(use, weight * cov.reshape(n, k), 0.0)
    return out, observed & (out.sum(1) > 0), prior


def _rows_per_call(n: int, max_points_per_call: int) -> int:
    return max(1, min(_ROWS_PER_CALL.get(n, 8), max_points_per_call // n))


def evaluate_pairs(
    fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    field: torch.Tensor,
    p_W: torch.Tensor,
    max_points_per_call: int,
    n_fields: int,
    capacity: int,
    channels: int = 4,
) -> torch.Tensor:
    """Evaluate f_field(p) for P pairs by sorting by field and padding to equal rows.

    The rows are laid out on the device (``pair_inference.row_layout``) for the most rows
    ``n_fields`` fields can need, so nothing is read back; padding rows are evaluated too.

    Args:
        fn: ``bank.infer`` or ``bank.forward``: (field_ids [B], p_W [B, N, 3]) -> [B, N, 4].
        field: int64 [P] field id of each pair.
        p_W: [P, 3] point of each pair (may require grad).
        max_points_per_call: Bound of B * N per call (memory).
        n_fields: Bound of the distinct fields among the pairs.
        capacity: Bound of the field ids.
        channels: Outputs per point of ``fn``.

    Returns:
        [P, channels] raw outputs in pair order.
    """
    P = field.shape[0]
    if P == 0:
        return p_W.new_zeros((0, channels))
    n = row_length(P, n_fields, _ROW_LENGTHS, _ROW_OVERHEAD_POINTS)
    # every call gets exactly `step` rows: few distinct shapes for the bank's compiled path
    step = _rows_per_call(n, max_points_per_call)
    n_rows = -(-max_rows(P, n_fields, n) // step) * step
    order = torch.argsort(field, stable=True)
    slot_sorted, row_field = row_layout(field[order], n, n_rows, capacity)
    slot = torch.empty_like(slot_sorted).index_copy_(0, order, slot_sorted)
    buf = p_W.new_zeros((n_rows * n, 3)).index_copy(0, slot, p_W).reshape(-1, n, 3)
    outs = [fn(row_field[i : i + step], buf[i : i + step]) for i in range(0, n_rows, step)]
    out = outs[0] if len(outs) == 1 else torch.cat(outs)
    return out.reshape(-1, channels)[slot]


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
    neighbours: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> Blended | None:
    """:func:`blend` of one chunk by the numba kernel (``map.cpu_kernels``), None where it
    does not apply (GPU, other encodings, not compiled yet, ``cfg.cpu_kernels`` off)."""
    with_net = not prior_only
    if not cfg.cpu_kernels or not cpu_kernels.applies(bank, p_W.shape[0], with_net, coherent):
        return None  # (before the neighbour search, which the torch path would repeat)
    pts = p_W.numpy()
    ids, dist = neighbours or nearest_fields(bank, index, pts, cfg)
    done = cpu_kernels.blend_points(
        bank, pts, ids.numpy(), dist.numpy(), cfg, with_net, coherent, with_color
    )
    if done is None:
        return None
    out = torch.from_numpy(done[0])
    return Blended(out[:, 3], out[:, :3] if with_color else None, torch.from_numpy(done[1]))


def nearest_fields(
    bank: Any, index: FieldIndex, p_W: Any, cfg: QueryConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``cfg.knn`` nearest indexed fields of host points (``FieldIndex.knn``) within the
    search radius: ``(ids int64 [N, k], dist float32 [N, k])``, for :func:`blend`'s and the
    prior gradient's ``neighbours``."""
    return index.knn(p_W, cfg.knn, max_distance_m=search_radius_m(bank, cfg))


def blend(
    bank: Any,
    index: FieldIndex,
    p_W: torch.Tensor,
    cfg: QueryConfig,
    with_color: bool = False,
    prior_only: bool = False,
    coherent: bool = False,
    neighbours: tuple[torch.Tensor, torch.Tensor] | None = None,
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
        neighbours: The points' nearest fields (:func:`nearest_fields`), found already; the
            numba kernel uses them instead of searching again.

    Returns:
        The blended outputs on the bank's device.
    """
    p_W = upload(p_W.reshape(-1, 3), torch.device(bank.device))
    parts = []
    with torch.no_grad():
        for start in range(0, p_W.shape[0], cfg.chunk_points):
            stop = start + cfg.chunk_points
            chunk = p_W[start:stop]
            near = None if neighbours is None else tuple(t[start:stop] for t in neighbours)
            part = _blend_kernel(bank, index, chunk, cfg, with_color, prior_only, coherent, near)
            if part is None:
                pairs = find_pairs(bank, index, chunk, cfg, with_color)
                if prior_only:
                    vals = pairs.prior
                    if vals is None:
                        vals = prior_pairs(bank, pairs.field, pairs.p_W)
                elif pairs.prior is not None:
                    vals = bank.infer_pairs(pairs.field, pairs.p_W, prior=pairs.prior)
                else:
                    vals = bank.infer_pairs(pairs.field, pairs.p_W)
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
