"""Mesh blocks found from the fields' priors: only blocks the fused surface passes through.

Without a prior every block that meets a field sphere is a candidate (most hold free space);
with it, the grid points near the fused surface are known, so the candidates are the blocks
within one grid spacing of them: about a quarter of the sphere blocks in an apartment.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ngm_service.map.prior import TSDF_SCALE
from ngm_service.map.prior_bricks import BRICK, UNOBSERVED
from ngm_service.queries import mesh_blocks as mb

NEAR_S = 0.35
"""|s| of the grid points kept as surface evidence: a surface point is at most half a grid
diagonal (0.87 spacing) from a grid point, under 0.35 tau at the defaults."""


CELL_VOXELS = 4
"""Voxels per edge of the cells whose lattice points the prior is evaluated at (the block
edge is a multiple of it, else the whole block is one cell)."""
MAX_CELLS = 1 << 26
"""Largest dense cell grid over the map (bytes); coarser cells beyond."""


def surface_reach_m(bank: Any) -> float:
    """How far (per axis) from a near-surface prior grid point the surface is looked for: one
    grid spacing (a surface point is within half of one of a field's grid points), or half
    the truncation where the fields that overlap there disagree (pose noise) by more."""
    return max(float(bank.prior.spacing_m), 0.5 * float(bank.truncation_m))


def prior_margin_m(bank: Any, grid: mb.Grid) -> float:
    """How far a change of a prior's grid values reaches into the mesh: a trilinear cell,
    the reach of the surface search (``surface_reach_m``) and a voxel of the lattice."""
    return float(bank.prior.spacing_m) + surface_reach_m(bank) + grid.voxel_m


def prior_surface_blocks(
    bank: Any, grid: mb.Grid, field_ids: torch.Tensor, bounds: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray | None, int]:
    """The blocks (sorted, unique int64 ``[m, 3]``) within reach (``surface_reach_m``) of an
    observed grid point with ``|s| < NEAR_S`` of fields ``field_ids``, and which of their
    cells are: uint8 ``[m, nc, nc, nc]`` with the voxels per cell edge (numba kernel), or None
    and ``grid.cells`` (torch path: whole blocks).

    Args:
        bank: A field bank with ``prior``.
        grid: The mesh lattices.
        field_ids: Fields to mesh.
        bounds: Optional [2, 3] (min, max) world box the blocks must meet.
    """
    ids = field_ids.to(bank.prior.device).long()
    if ids.numel() == 0:
        return np.empty((0, 3), np.int64), None, grid.cells
    if bounds is not None:  # fields that cannot reach the box need no cells at all
        ids = _fields_near(bank, ids, bounds, surface_reach_m(bank))
        if ids.numel() == 0:
            return np.empty((0, 3), np.int64), None, grid.cells
    marked = _marked_cells(bank, grid, ids)
    if marked is None:
        blocks, masks, sub = _near_blocks(bank, grid, ids), None, grid.cells
    else:
        blocks, masks, sub = marked
    if bounds is not None and len(blocks):
        box_lo, box_hi = blocks * grid.block_m, (blocks + 1) * grid.block_m
        keep = np.all(box_hi >= bounds[0], 1) & np.all(box_lo <= bounds[1], 1)
        blocks = blocks[keep]
        masks = None if masks is None else masks[keep]
    return blocks.astype(np.int64), masks, sub


def _fields_near(bank: Any, ids: torch.Tensor, bounds: np.ndarray, reach: float) -> torch.Tensor:
    """The fields of ``ids`` whose cube (with ``reach``) meets the world box ``bounds``."""
    centers = bank.centers_W()[ids].double().cpu().numpy()
    span = float(bank.radius_m) * np.sqrt(3.0) + reach
    keep = np.all(centers + span >= bounds[0], 1) & np.all(centers - span <= bounds[1], 1)
    return ids[torch.from_numpy(keep).to(ids.device)]


def _block_range(bank: Any, grid: mb.Grid, ids: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The first and last block (per axis) the fields ``ids`` may mark."""
    centers = bank.centers_W()[ids].double().cpu().numpy()
    span = float(bank.radius_m) * np.sqrt(3.0) + surface_reach_m(bank)  # a rotated corner
    lo_b = np.floor((centers.min(0) - span) / grid.block_m).astype(np.int64)
    hi_b = np.floor((centers.max(0) + span) / grid.block_m).astype(np.int64)
    return lo_b, hi_b


def _marked_cells(bank: Any, grid: mb.Grid, ids: torch.Tensor, sub: int | None = None):
    """(blocks, cell masks, voxels per cell) by ``numba_surface.mark_surface_cells``; None
    where the kernels do not serve (not on CPU, numba missing or failed).

    The cells are marked on a dense grid over the fields' blocks: coarser cells when it would
    exceed ``MAX_CELLS``, and fields far apart (a map spread over kilometres) in groups, each
    with its own grid."""
    from ngm_service.map import cpu_kernels

    if bank.device.type != "cpu" or cpu_kernels.ready() is None:
        return None
    lo_b, hi_b = _block_range(bank, grid, ids)
    if sub is None:
        sub = CELL_VOXELS if grid.cells % CELL_VOXELS == 0 else grid.cells
        while _cells(lo_b, hi_b, grid.cells // sub) > MAX_CELLS and sub < grid.cells:
            sub = next(s for s in range(sub + 1, grid.cells + 1) if grid.cells % s == 0)
    if _cells(lo_b, hi_b, grid.cells // sub) > MAX_CELLS and ids.numel() > 1:
        return _marked_in_halves(bank, grid, ids, sub)
    return _mark(bank, grid, ids, sub, lo_b, hi_b)


def _cells(lo_b: np.ndarray, hi_b: np.ndarray, nc: int) -> int:
    return int(np.prod((hi_b - lo_b + 1).astype(np.float64))) * nc**3


def _marked_in_halves(bank: Any, grid: mb.Grid, ids: torch.Tensor, sub: int):
    """``_marked_cells`` of the two halves of ``ids`` split along their longest axis, merged
    (a block both halves mark gets the union of their cells)."""
    centers = bank.centers_W()[ids].double().cpu().numpy()
    axis = int(np.argmax(np.ptp(centers, axis=0)))
    order = torch.from_numpy(np.argsort(centers[:, axis], kind="stable")).to(ids.device)
    half = ids.numel() // 2
    parts = [_marked_cells(bank, grid, ids[order[:half]], sub),
             _marked_cells(bank, grid, ids[order[half:]], sub)]  # fmt: skip
    if any(p is None for p in parts):
        return None
    blocks = np.concatenate([p[0] for p in parts])
    masks = np.concatenate([p[1] for p in parts])
    uniq, inverse = np.unique(blocks, axis=0, return_inverse=True)
    merged = np.zeros((len(uniq), *masks.shape[1:]), masks.dtype)
    np.maximum.at(merged, inverse.reshape(-1), masks)
    return uniq.astype(np.int64), merged, sub


def _mark(bank: Any, grid: mb.Grid, ids: torch.Tensor, sub: int, lo_b: Any, hi_b: Any):
    from ngm_service.map import cpu_kernels, numba_surface

    prior, reach = bank.prior, surface_reach_m(bank)
    nc = grid.cells // sub
    extent = (hi_b - lo_b + 1) * nc
    out = np.zeros(int(np.prod(extent)), np.uint8)
    ok = cpu_kernels.run_kernel(
        "surface cells", numba_surface.mark_surface_cells, prior.kernel_arrays(False),
        np.ascontiguousarray(ids.cpu().numpy(), np.int64),
        np.ascontiguousarray(bank.T_W_F.double().cpu().numpy()), int(prior.n),
        float(prior.spacing_m), float(prior.radius_m), int(NEAR_S * TSDF_SCALE), reach,
        float(sub * grid.voxel_m), lo_b * nc, extent.astype(np.int64), out,
    )  # fmt: skip
    if not ok:
        return None
    nb = hi_b - lo_b + 1
    cells = out.reshape(nb[0], nc, nb[1], nc, nb[2], nc).transpose(0, 2, 4, 1, 3, 5)
    hit = cells.reshape(*nb, -1).any(-1)
    blocks = np.argwhere(hit) + lo_b  # x-major: sorted
    return blocks.astype(np.int64), np.ascontiguousarray(cells[hit]), sub


def _near_blocks(bank: Any, grid: mb.Grid, ids: torch.Tensor) -> np.ndarray:
    """Torch/numpy path of :func:`prior_surface_blocks`: whole blocks."""
    prior = bank.prior
    limit = int(NEAR_S * TSDF_SCALE)
    ijk, row = _near_points(prior, ids, limit)
    if row.numel() == 0:
        return np.empty((0, 3), np.int64)
    p_F = ijk * prior.spacing_m - prior.radius_m
    T = bank.T_W_F[ids].double()[row]  # [P, 4, 4]
    p_W = (torch.einsum("pij,pj->pi", T[:, :3, :3], p_F) + T[:, :3, 3]).cpu().numpy()
    d = surface_reach_m(bank)
    corners = np.array([[a, b, c] for a in (-d, d) for b in (-d, d) for c in (-d, d)])
    keys = np.floor((p_W[:, None, :] + corners[None]) / grid.block_m).astype(np.int64)
    # unique rows, x-major sorted; no dense grid over the map's extent (kilometres apart)
    return np.unique(keys.reshape(-1, 3), axis=0)


def _near_points(prior: Any, ids: torch.Tensor, limit: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Grid indices (float64 ``[P, 3]``) of the observed points of fields ``ids`` with
    ``|tsdf| < limit``, and the row in ``ids`` of each: only surface bricks hold such
    points (``map.prior_bricks``)."""
    bricks = prior.bricks
    table = bricks.table[ids].long()  # [F, nb^3]
    row, b = torch.nonzero(table >= 0, as_tuple=True)
    e = table[row, b]
    t = bricks.surface.arrays["tsdf"][e]  # [k, 64]
    near = (t != UNOBSERVED) & (t.int().abs() < limit)
    k, lo = torch.nonzero(near, as_tuple=True)
    nb, B = bricks.nb, BRICK
    bk = b[k]
    ijk = torch.stack(
        [
            (bk // (nb * nb)) * B + lo // (B * B),
            ((bk // nb) % nb) * B + (lo // B) % B,
            (bk % nb) * B + lo % B,
        ],
        dim=1,
    )
    return ijk.double(), row[k]


def prior_block_volumes(
    bank: Any,
    index: Any,
    cfg: Any,
    grid: mb.Grid,
    blocks: np.ndarray,
    masks: np.ndarray | None = None,
    sub: int | None = None,
):
    """float32 ``[B, cells + 1, cells + 1, cells + 1]`` blended prior SDF (metres, NaN where
    unobserved) on the fine lattice of ``blocks``, by the numba kernel; None where it does not
    apply (not on CPU, numba missing or ``cfg.cpu_kernels`` off: the caller evaluates points).

    Equals ``blend(prior_only=True)`` at the lattice points up to float rounding; with
    ``masks`` (uint8 ``[B, nc, nc, nc]`` cells of ``sub`` voxels, from
    :func:`prior_surface_blocks`) only at the corners of marked cells, NaN elsewhere.
    """
    from ngm_service.map import cpu_kernels
    from ngm_service.queries.blend import search_radius_m

    if not cfg.cpu_kernels or bank.device.type != "cpu" or cpu_kernels.ready() is None:
        return None
    from ngm_service.map import numba_prior

    ids, centers = index.field_ids, index.centers_W
    search = search_radius_m(bank, cfg)
    mid = (blocks + 0.5) * grid.block_m
    reach = search + grid.block_m * np.sqrt(3) / 2
    near = np.linalg.norm(mid[:, None, :] - centers[None], axis=2) < reach  # [B, F]
    width = max(2, int(near.sum(1).max(initial=0)))
    local = np.full((len(blocks), width), -1, np.int64)
    for b in range(len(blocks)):
        hit = ids[near[b]]
        local[b, : len(hit)] = hit
    if masks is None:
        masks, sub = np.ones((len(blocks), 1, 1, 1), np.uint8), grid.cells
    prior = bank.prior
    m = grid.cells + 1
    out = np.empty((len(blocks), m, m, m), np.float32)
    f32 = np.float32
    numba_prior.prior_volumes(
        np.ascontiguousarray(blocks, np.int64), int(grid.cells), float(grid.voxel_m), local,
        np.ascontiguousarray(bank.centers_W().cpu().numpy(), np.float64),
        np.ascontiguousarray(bank.T_W_F.cpu().numpy(), f32), f32(bank.radius_m), float(search),
        f32(0.5 / bank.radius_m), f32(cfg.distance_factor), f32(cfg.skip_weight),
        f32(bank.truncation_m), prior.kernel_arrays(False), int(prior.n),
        np.ascontiguousarray(masks, np.uint8), int(sub), out,
    )  # fmt: skip
    return out


def prior_gradient(
    bank: Any,
    index: Any,
    cfg: Any,
    p_W: torch.Tensor,
    eps_m: float,
    neighbours: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """float32 ``[N, 3]`` gradient (per metre) of the blended prior s at points, on the
    points' device: central differences ``eps_m`` apart of each field's prior, with the
    point's own blending weights (numba kernel on CPU, else differences of
    ``blend(prior_only=True)``, which stay on the device: nothing is read back, issue 17).
    ``neighbours``: the points' nearest fields, found already (``blend.nearest_fields``)."""
    from ngm_service.map import cpu_kernels
    from ngm_service.queries.blend import blend, nearest_fields

    if cfg.cpu_kernels and bank.device.type == "cpu" and cpu_kernels.ready() is not None:
        from ngm_service.map import numba_prior

        pts = p_W.detach().cpu().float().contiguous()
        ids, dist = neighbours or nearest_fields(bank, index, pts.numpy(), cfg)
        grad = np.zeros((pts.shape[0], 3), np.float32)
        f32, prior = np.float32, bank.prior
        numba_prior.prior_gradient(
            pts.numpy(), ids.numpy().astype(np.int64), dist.numpy().astype(f32),
            np.ascontiguousarray(bank.T_W_F.cpu().numpy(), f32), f32(0.5 / bank.radius_m),
            f32(cfg.distance_factor), f32(cfg.skip_weight), f32(eps_m),
            prior.kernel_arrays(False), int(prior.n), grad,
        )  # fmt: skip
        return torch.from_numpy(grad)
    p = p_W.detach().float()
    eye = torch.eye(3, dtype=p.dtype, device=p.device) * eps_m
    steps = torch.cat([eye, -eye])  # +x, +y, +z, -x, -y, -z: one blend of all six probes
    probes = (p[None] + steps[:, None, :]).reshape(-1, 3)
    s = blend(bank, index, probes, cfg, prior_only=True).s.reshape(6, -1)
    return ((s[:3] - s[3:]) / (2 * eps_m)).T.contiguous()
