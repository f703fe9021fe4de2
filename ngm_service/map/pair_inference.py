"""Evaluate (field, point) pairs without padding the encoding: the fast path of every query.

The batched ``FieldBank.forward`` wants equal-length rows per field, so a query with a few
points in each of many fields pays for its padding and for a copy of every row's tables
(0.5 MB a field). Here instead the encoding runs on the flat list of pairs: each pair carries
its field's pose, lattice shift and table offset into the bank's own (uncopied) tables, so the
index maths and the gather cost exactly one evaluation per pair. Only the tiny per-field MLP
is batched by padded rows (a 32 x 16 matmul per point, where padding is cheap).

Pairs are evaluated in buckets of fixed sizes (``PAIR_BUCKETS``), the last one padded, so
that the compiled index maths sees two shapes however many points a query has.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from ngm_service.core.transfer import on

if TYPE_CHECKING:
    from ngm_service.map.field_bank import FieldBank

PAIR_BUCKETS = (2048, 65536)
"""Pairs per encoding call: large buckets first, the rest in small ones (``bucket_chunks``)."""
_MLP_ROW_LENGTHS = (16, 64, 256, 1024, 4096)
_MLP_ROW_OVERHEAD = 32  # points' worth of per-row cost (weight gather, bmm setup)
_INT32_LIMIT = 2**31
_SMALL_CALLS_PER_LARGE = 16  # small-bucket calls that cost as much as one large one


def row_layout(field_sorted: Tensor, n: int, n_rows: int, capacity: int) -> tuple[Tensor, Tensor]:
    """Cut the runs of a field-sorted pair list into rows of ``n``, on its device.

    Every shape is known on the host: a caller sizes ``n_rows`` by :func:`max_rows` (padding
    rows repeat the last field), so nothing waits for the data (issue 17).

    Args:
        field_sorted: int64 ``[P]`` field ids, ascending, below ``capacity``.
        n: Row length.
        n_rows: Rows to lay out (at least the rows the runs need).
        capacity: Bound of the field ids.

    Returns:
        slot: ``[P]`` position ``row * n + col`` of each pair; row_field: ``[n_rows]`` field of
        each row.
    """
    f = field_sorted
    ids = torch.arange(capacity + 1, device=f.device)
    first = torch.searchsorted(f, ids)  # [C + 1] first pair of each field's run
    rows = (first[1:] - first[:-1] + (n - 1)) // n  # [C]
    row_end = torch.cumsum(rows, 0)
    rank = torch.arange(f.shape[0], device=f.device) - first[f]
    slot = (row_end[f] - rows[f] + rank // n) * n + rank % n
    r = torch.arange(n_rows, device=f.device)
    row_field = torch.searchsorted(row_end, r, right=True)
    return slot, row_field.clamp_max(max(capacity - 1, 0))


def max_rows(n_pairs: int, n_fields: int, n: int) -> int:
    """Rows of length ``n`` that any ``n_pairs`` pairs of ``n_fields`` fields can need."""
    return -(-n_pairs // n) + min(n_fields, n_pairs)


def row_length(n_pairs: int, n_fields: int, lengths: tuple[int, ...], overhead: int) -> int:
    """The row length of least padded size (plus per-row ``overhead``) in the worst case."""
    return min(lengths, key=lambda n: max_rows(n_pairs, n_fields, n) * (n + overhead))


def mlp_layout(field_sorted: Tensor, n_fields: int, capacity: int) -> tuple[Tensor, Tensor, int]:
    """Rows of the per-field MLPs for a field-sorted pair list of at most ``n_fields``
    distinct fields below ``capacity``: :func:`row_layout` at the ``_MLP_ROW_LENGTHS`` length
    of least worst-case cost.

    Returns:
        ``(slot [P], row_field [R], n)``: each pair's position ``row * n + col``, each row's
        field, and the row length.
    """
    P = field_sorted.shape[0]
    n = row_length(P, n_fields, _MLP_ROW_LENGTHS, _MLP_ROW_OVERHEAD)
    slot, row_field = row_layout(field_sorted, n, max_rows(P, n_fields, n), capacity)
    return slot, row_field, n


def _tables_and_base(bank: FieldBank, field: Tensor) -> tuple[Tensor, Tensor]:
    """Flat tables and each pair's int32 offset into them.

    The bank's own tables are used in place while every offset fits int32 (16k fields of the
    paper's size); beyond that only the queried fields' tables are copied.
    """
    per_field = bank.encoding.field_stride
    table = bank.params["table"]
    if table.shape[0] * per_field < _INT32_LIMIT:
        return table.reshape(-1), (field * per_field).to(torch.int32)
    uniq, local = torch.unique(field, return_inverse=True)
    return table.index_select(0, uniq).reshape(-1), (local * per_field).to(torch.int32)


def bucket_chunks(n_pairs: int) -> list[tuple[int, int, int]]:
    """``(start, stop, bucket)`` encoding calls for ``n_pairs`` pairs.

    Full large buckets first; the rest goes in small buckets, unless that takes more calls than
    a padded large bucket costs (measured, 12 levels, 60 fields, 2-core CPU: 1.0 ms per 2,048
    pairs, 16 ms per 65,536): a coalesced batch of eight 1,000-point queries (~15k pairs)
    takes 8 small calls instead of a large bucket padded 4x.
    """
    small, large = PAIR_BUCKETS[0], PAIR_BUCKETS[-1]
    chunks, start = [], 0
    while n_pairs - start >= large:
        chunks.append((start, start + large, large))
        start += large
    if -(-(n_pairs - start) // small) > _SMALL_CALLS_PER_LARGE:
        return [*chunks, (start, n_pairs, large)]
    while start < n_pairs:
        chunks.append((start, min(start + small, n_pairs), small))
        start += small
    return chunks


def _bucket_args(
    bank: FieldBank, field: Tensor, p_W: Tensor
) -> Iterator[tuple[int, tuple[Tensor, Tensor, Tensor], Tensor]]:
    """Per encoding call: the count of real pairs, ``(u, table, shift)`` and ``base`` as
    :meth:`Encoding.encode` takes them (the last bucket padded by repeating its last pair: a
    valid point of a valid field). Each bucket's poses and shifts are gathered straight into
    the layout the index maths reads (``[3, b]`` and ``[L, 3, b]``), not for all pairs first
    and copied out bucket by bucket."""
    table, base = _tables_and_base(bank, field)
    scale = 0.5 / bank.radius_m
    for start, stop, size in bucket_chunks(field.shape[0]):
        f_b, p_b, base_b = field[start:stop], p_W[start:stop], base[start:stop]
        pad = size - (stop - start)
        if pad:
            f_b = torch.cat([f_b, f_b[-1:].expand(pad)])
            p_b = torch.cat([p_b, p_b[-1:].expand(pad, 3)])
            base_b = torch.cat([base_b, base_b[-1:].expand(pad)])
        T = bank.T_W_F.index_select(0, f_b)  # [b, 4, 4]
        # u = R^T (p - t) / (2 r) + 1/2 as [3, b] rows: the index maths reads each
        # coordinate contiguously
        u3 = torch.einsum("pji,pj->ip", T[:, :3, :3], p_b - T[:, :3, 3]) * scale + 0.5
        # whole rows (a [L, 3] shift per pair, one cache line), then the [L, 3, b] layout
        sh_b = bank.shift.index_select(0, f_b).permute(1, 2, 0)
        # the compiled kernel's signature includes strides: the same layout every call
        args = (u3.contiguous()[None].transpose(1, 2), table, sh_b.contiguous()[None])
        yield stop - start, args, base_b[None]


def encode_pairs(bank: FieldBank, field: Tensor, p_W: Tensor, allow_new: bool) -> Tensor:
    """``[L * C, P]`` features of pairs (any order), bucket by bucket."""
    parts = [
        bank.encoding.encode(*args, allow_new, base=base)[0, :, :n]
        for n, args, base in _bucket_args(bank, field, p_W)
    ]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def mlp_pairs(bank: FieldBank, field_sorted: Tensor, feat: Tensor, n_fields: int) -> Tensor:
    """``[P, 4]`` raw outputs of the per-field MLPs on ``feat [D, P]`` (pairs sorted by field,
    of at most ``n_fields`` distinct fields; rows laid out on the device)."""
    slot, row_field, n = mlp_layout(field_sorted, n_fields, int(bank.capacity))
    R, D = row_field.shape[0], feat.shape[0]
    x = feat.new_zeros((D, R * n)).index_copy_(1, slot, feat).view(D, R, n)
    p = bank.params
    # the rows' features stay [D, R, n] (a bmm of the [R, D, n] view would copy them) and
    # the bias is added in place (baddbmm expands it into a copy of h first)
    h = torch.einsum("rhd,drn->rhn", p["w1"][row_field], x)
    h = h.add_(p["b1"][row_field, :, None]).relu_()
    out = torch.baddbmm(p["b2"][row_field, :, None], p["w2"][row_field], h)  # [R, 4, n]
    return out.transpose(1, 2).reshape(R * n, -1).index_select(0, slot)


def pair_outputs(
    bank: FieldBank,
    field: Tensor,
    p_W: Tensor,
    allow_new: bool = False,
    prior: Tensor | None = None,
) -> tuple[Tensor, Tensor | None]:
    """Raw outputs ``[P, 4]`` and the prior's coverage ``[P]`` (ones without prior; None
    when ``prior`` was given) of field ``field[i]`` at ``p_W[i]``, differentiable in ``p_W``
    (the eager encoding then runs).

    Same as :func:`infer_pairs` (which calls it without autograd); the SDF gradient uses it
    to differentiate the blend without padding the encoding. ``prior``: the prior's
    ``(r, g, b, s)`` at the pairs, read already (:func:`prior_values`), added instead of
    reading it again.
    """
    if field.shape[0] == 0:
        return p_W.new_zeros((0, 4)), p_W.new_zeros(0)
    field, p_W = on(field, bank.device, torch.long), on(p_W, bank.device, torch.float32)
    order = torch.argsort(field, stable=True)
    field_s = field[order]
    feat = encode_pairs(bank, field_s, p_W[order], allow_new)
    raw = mlp_pairs(bank, field_s, feat, bank.alive_count())
    out = raw.new_empty(raw.shape).index_copy(0, order, raw)
    if bank.prior is None:
        return out, out.new_ones(out.shape[0])
    if prior is not None:
        return out + on(prior, out.device, out.dtype), None
    s, rgb, cov = bank.prior.sample(field, unit_cube_pairs(bank, field, p_W))
    return out + torch.cat([rgb, s[:, None]], dim=1), cov


@torch.no_grad()
def infer_pairs(
    bank: FieldBank,
    field: Tensor,
    p_W: Tensor,
    *,
    allow_new: bool = False,
    prior: Tensor | None = None,
) -> Tensor:
    """Raw outputs ``(r, g, b, s)`` of field ``field[i]`` at ``p_W[i]`` for P pairs.

    Args:
        bank: The field bank.
        field: int64 ``[P]`` field ids (any order; alive fields).
        p_W: ``[P, 3]`` world points.
        allow_new: May start a (background) compile for a bucket shape not compiled yet.
        prior: ``[P, 4]`` the prior at the pairs, read already (:func:`prior_values`).

    Returns:
        ``[P, 4]`` in the order of the pairs.
    """
    return pair_outputs(bank, field, p_W, allow_new, prior)[0]


def unit_cube_pairs(bank: FieldBank, field: Tensor, p_W: Tensor) -> Tensor:
    """``[P, 3]`` unit-cube coordinates ``R^T (p - t) / (2 r) + 1/2`` of pairs."""
    T = bank.T_W_F.index_select(0, field)
    p_F = torch.einsum("pji,pj->pi", T[:, :3, :3], p_W - T[:, :3, 3])
    return p_F * (0.5 / bank.radius_m) + 0.5


def prior_values(
    bank: FieldBank,
    field: Tensor,
    p_W: Tensor,
    with_color: bool = True,
    valid: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """The prior of field ``field[i]`` at ``p_W[i]``: ``(r, g, b, s) [P, 4]`` and its
    coverage ``[P]`` (``with_color=False``: the colour is not read, left at no data;
    ``valid``: the pairs to read, the others have none)."""
    field = on(field, bank.device, torch.long)
    u = unit_cube_pairs(bank, field, on(p_W, bank.device, torch.float32))
    s, rgb, cov = bank.prior.sample(field, u, with_color=with_color, valid=valid)
    return torch.cat([rgb, s[:, None]], dim=1), cov


def warm_up_pairs(bank: FieldBank, wait: bool) -> None:
    """Compile (when enabled) the encoding for every pair bucket.

    Only starts the compiles (no evaluation: an eager 65k-pair bucket takes about a second on a
    2-core CPU, which a service's first query would wait for); ``wait`` blocks until done.
    """
    ids = bank.alive_ids()
    fid = int(ids[0]) if ids.numel() else 0
    for size in PAIR_BUCKETS:
        field = torch.full((size,), fid, dtype=torch.long, device=bank.device)
        p_W = bank.T_W_F[fid, :3, 3].expand(size, 3).contiguous()
        with torch.no_grad():
            for _, args, base in _bucket_args(bank, field, p_W):
                bank.encoding.prepare_inference(*args, base=base)
    if wait:
        bank.encoding.wait_compiled()


def bucket_count(n_pairs: int) -> int:
    """Encoding calls of ``n_pairs`` pairs (for docs and tests)."""
    return max(1, len(bucket_chunks(n_pairs)))


def prior_pairs(bank: FieldBank, field: Tensor, p_W: Tensor) -> Tensor:
    """``[P, 4]`` prior alone ``(r, g, b, s)`` of field ``field[i]`` at ``p_W[i]``."""
    if field.shape[0] == 0:
        return p_W.new_zeros((0, 4))
    field = on(field, bank.device, torch.long)
    s, rgb, _cov = bank.prior.sample(field, unit_cube_pairs(bank, field, on(p_W, bank.device)))
    return torch.cat([rgb, s[:, None]], dim=1)
