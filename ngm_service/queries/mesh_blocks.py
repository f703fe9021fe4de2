"""Block geometry of mesh extraction: candidate blocks, coarse surface search, dense volumes.

The world is cut into a fixed lattice of fine samples g * voxel (g integer), grouped into cubic
blocks of ``cells`` voxels (``cells + 1`` samples a side, one shared layer between neighbours),
so block results stay valid between extractions. A coarse lattice of ``factor`` voxels finds the
cells near the surface; fine samples are evaluated only in their closure and the rest of a block's
volume is the trilinear upsampling of the coarse values (same sign, no zero crossing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_MARGIN = 1.25


@dataclass(frozen=True)
class Grid:
    """Fine/coarse lattices of one extraction.

    Attributes:
        voxel_m: Fine sample spacing, metres.
        cells: Voxels per block edge.
        factor: Voxels per coarse cell (divides ``cells``); 1 = no coarse pass.
        threshold_m: |SDF| below which a coarse corner marks its cells as near the surface.
    """

    voxel_m: float
    cells: int
    factor: int
    threshold_m: float

    @property
    def block_m(self) -> float:
        """Block edge length, metres."""
        return self.cells * self.voxel_m

    @property
    def coarse_per_block(self) -> int:
        """Coarse cells per block edge."""
        return self.cells // self.factor


def make_grid(
    voxel_m: float, cells: int, factor: int, truncation_m: float, margin: float = _MARGIN
) -> Grid:
    """Choose the coarse factor so that a coarse cell's half diagonal stays inside the band.

    Args:
        voxel_m: Fine voxel, metres.
        cells: Requested voxels per block edge (rounded up to a multiple of 8).
        factor: Requested voxels per coarse cell (halved until it fits).
        truncation_m: tau; SDF values saturate beyond it.
        margin: Safety factor on the half diagonal (>= 1; exact for a 1-Lipschitz SDF).

    Returns:
        The grid.
    """
    cells = max(8, int(math.ceil(cells / 8) * 8))
    f = 1 << math.floor(math.log2(max(1, factor)))
    while f > 1 and (cells % f or f * voxel_m * math.sqrt(3) / 2 * margin > 0.9 * truncation_m):
        f //= 2
    threshold = f * voxel_m * math.sqrt(3) / 2 * margin
    return Grid(voxel_m=voxel_m, cells=cells, factor=f, threshold_m=threshold)


def candidate_blocks(
    grid: Grid, centers_W: np.ndarray, radius_m: float, bounds: np.ndarray | None
) -> np.ndarray:
    """Blocks whose box intersects at least one field sphere (and the bounds).

    Args:
        grid: The lattices.
        centers_W: [n, 3] field centres.
        radius_m: Field radius.
        bounds: Optional [2, 3] (min, max) world box.

    Returns:
        int64 [m, 3] unique block indices, sorted.
    """
    if len(centers_W) == 0:
        return np.empty((0, 3), np.int64)
    size = grid.block_m
    span = math.ceil(2 * radius_m / size) + 1
    offs = np.stack(np.meshgrid(*[np.arange(span + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    lo = np.floor((centers_W - radius_m) / size).astype(np.int64)
    blocks = (lo[:, None, :] + offs[None]).reshape(-1, 3)
    owner = np.repeat(np.arange(len(centers_W)), len(offs))
    box_lo, box_hi = blocks * size, (blocks + 1) * size
    c = centers_W[owner]
    gap = np.maximum(0.0, np.maximum(box_lo - c, c - box_hi))
    keep = (gap**2).sum(1) < radius_m**2
    if bounds is not None:
        keep &= np.all(box_hi >= bounds[0], 1) & np.all(box_lo <= bounds[1], 1)
    return np.unique(blocks[keep], axis=0)


def blocks_near(
    grid: Grid, blocks: np.ndarray, points_W: np.ndarray, radius_m: float
) -> np.ndarray:
    """bool [m]: blocks (with their coarse halo) within ``radius_m`` of any point."""
    if len(points_W) == 0 or len(blocks) == 0:
        return np.zeros(len(blocks), bool)
    from scipy.spatial import cKDTree

    halo = grid.factor * grid.voxel_m
    centre = (blocks + 0.5) * grid.block_m
    half_diag = (grid.block_m / 2 + halo) * math.sqrt(3)
    tree = cKDTree(points_W)
    d, _ = tree.query(centre, k=1, distance_upper_bound=radius_m + half_diag)
    near = np.isfinite(d)
    if near.any():  # exact box test for the candidates the ball test kept
        idx = np.nonzero(near)[0]
        lo = blocks[idx] * grid.block_m - halo
        hi = (blocks[idx] + 1) * grid.block_m + halo
        hits = tree.query_ball_point(centre[idx], r=radius_m + half_diag)
        for j, (i, cand) in enumerate(zip(idx, hits, strict=True)):
            p = points_W[cand]
            gap = np.maximum(0.0, np.maximum(lo[j] - p, p - hi[j]))
            near[i] = bool(((gap**2).sum(1) < radius_m**2).any())
    return near


def blocks_meeting(
    grid: Grid, blocks: np.ndarray, boxes: np.ndarray, margin_m: float
) -> np.ndarray:
    """bool ``[m]``: blocks that meet any world box ``[k, 2, 3]`` (min, max) grown by
    ``margin_m``."""
    if not len(blocks) or not len(boxes):
        return np.zeros(len(blocks), bool)
    lo = blocks.astype(np.float64) * grid.block_m  # [m, 3]
    hi = lo + grid.block_m
    out = np.zeros(len(blocks), bool)
    for start in range(0, len(boxes), 256):  # [256, m, 3] at a time
        part = boxes[start : start + 256]
        meet = (lo[None] <= part[:, None, 1] + margin_m) & (hi[None] >= part[:, None, 0] - margin_m)
        out |= meet.all(-1).any(0)
    return out


def coarse_indices(grid: Grid, block: np.ndarray) -> np.ndarray:
    """int64 [(nc+3)^3, 3] global coarse sample indices of a block with a one-sample halo."""
    nc = grid.coarse_per_block
    ax = [np.arange(b * nc - 1, b * nc + nc + 2) for b in block]
    return np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)


def _membership(grid: Grid) -> np.ndarray:
    """[cells+1, nc+2]: fine sample f lies in (halo-local) coarse cell c."""
    f = np.arange(grid.cells + 1)
    m = np.zeros((grid.cells + 1, grid.coarse_per_block + 2), np.float32)
    m[f, f // grid.factor + 1] = 1.0
    on = f % grid.factor == 0
    m[f[on], f[on] // grid.factor] = 1.0
    return m


def _upsampling(grid: Grid) -> np.ndarray:
    """[cells+1, nc+3]: linear interpolation weights from halo coarse samples to fine ones."""
    f = np.arange(grid.cells + 1)
    lo = f // grid.factor + 1
    frac = (f % grid.factor) / grid.factor
    w = np.zeros((grid.cells + 1, grid.coarse_per_block + 3), np.float32)
    w[f, lo] = 1.0 - frac
    hi = np.minimum(lo + 1, grid.coarse_per_block + 2)
    w[f, hi] += frac
    return w


def fine_plan(grid: Grid, coarse_sdf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which fine samples of a block need the network, and the upsampled coarse volume.

    Args:
        grid: The lattices.
        coarse_sdf: [nc+3]^3 SDF (metres) at the block's halo coarse samples.

    Returns:
        needed: bool [cells+1]^3 fine samples to evaluate.
        volume: float32 [cells+1]^3 trilinear upsampling of the coarse values.
    """
    c = coarse_sdf
    corners = [
        c[i : i + c.shape[0] - 1, j : j + c.shape[1] - 1, k : k + c.shape[2] - 1]
        for i in (0, 1)
        for j in (0, 1)
        for k in (0, 1)
    ]
    stack = np.stack(corners)
    seen = np.isfinite(stack)
    with np.errstate(invalid="ignore"):
        lo = np.where(seen, stack, np.inf).min(0)
        hi = np.where(seen, stack, -np.inf).max(0)
        near = np.where(seen, np.abs(stack), np.inf).min(0) < grid.threshold_m
    active = near | ((lo < 0) & (hi > 0))
    needed = _separable(_membership(grid), active.astype(np.float32)) > 0
    # fine samples interpolated from an unobserved coarse sample stay unobserved (NaN)
    w = _upsampling(grid)
    unseen = ~np.isfinite(c)
    volume = _separable(w, np.where(unseen, 0.0, c).astype(np.float32))
    volume[_separable((w > 0).astype(np.float32), unseen.astype(np.float32)) > 0] = np.nan
    return needed, volume.astype(np.float32)


def _separable(m: np.ndarray, a: np.ndarray) -> np.ndarray:
    """out[x, y, z] = sum_abc m[x, a] m[y, b] m[z, c] a[a, b, c]."""
    t = np.tensordot(m, a, axes=(1, 0))
    t = np.tensordot(m, t, axes=(1, 1))
    t = np.tensordot(m, t, axes=(1, 2))
    return t.transpose(2, 1, 0)


def fine_indices(grid: Grid, block: np.ndarray, local: np.ndarray) -> np.ndarray:
    """int64 [n, 3] global fine sample indices of local sample indices of a block."""
    return local.astype(np.int64) + block[None, :] * grid.cells


def encode(idx: np.ndarray, lo: np.ndarray, extent: np.ndarray) -> np.ndarray:
    """Unique int64 keys of integer triples inside [lo, lo + extent)."""
    r = idx - lo
    return (r[:, 0] * extent[1] + r[:, 1]) * extent[2] + r[:, 2]
