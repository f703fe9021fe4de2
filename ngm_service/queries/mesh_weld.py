"""Per-block marching cubes and colours, unseen-face removal, welding across seams, export."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ngm_service.core.transfer import read_back, upload
from ngm_service.core.types import MeshResult
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries import mesh_blocks as mb
from ngm_service.queries.blend import blend, nearest_fields
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh_cache import WeldPlan, new_geometry_id
from ngm_service.queries.mesh_prior import prior_gradient
from ngm_service.queries.sdf import color_uint8


@dataclass
class Block:
    """Triangles of one block in global fine-lattice coordinates."""

    verts_idx: np.ndarray  # float64 [V, 3] global fine-lattice coordinates
    faces: np.ndarray  # int64 [F, 3]
    colors: np.ndarray  # uint8 [V, 3]
    offsets_m: np.ndarray | None = None  # float32 [V, 3] refinement off the lattice edge
    geometry: int = 0  # id of its marched triangles (mesh_cache.new_geometry_id; 0: none)

    def refinable(self) -> Block:
        """The same triangles, to be refined and coloured again (``finish_blocks``)."""
        return Block(self.verts_idx, self.faces, self.colors.copy(), None, self.geometry)


def march(volume: np.ndarray, block: np.ndarray, grid: mb.Grid) -> Block:
    """Marching cubes of one block volume (SDF metres, NaN = unobserved) in lattice coordinates.

    Cubes with an unobserved corner make no triangles (no spurious surface at sphere borders).
    """
    empty = Block(np.empty((0, 3)), np.empty((0, 3), np.int64), np.empty((0, 3), np.uint8))
    observed = np.isfinite(volume)
    if not observed.any() or not (np.nanmin(volume) < 0.0 < np.nanmax(volume)):
        return empty
    from skimage.measure import marching_cubes

    filled = np.where(observed, volume, np.float32(1.0))
    try:
        verts, faces, _n, _v = marching_cubes(
            filled, level=0.0, gradient_direction="descent", mask=_whole_cubes(observed)
        )
    except RuntimeError:  # no crossing inside the observed cubes
        return empty
    if len(faces) == 0:
        return empty
    verts_idx = verts.astype(np.float64) + block[None, :].astype(np.float64) * grid.cells
    colors = np.empty((len(verts), 3), np.uint8)
    return Block(verts_idx, faces.astype(np.int64), colors, None, new_geometry_id())


def _whole_cubes(observed: np.ndarray) -> np.ndarray:
    """Cube mask for ``marching_cubes``: true at a cube's far corner when all eight corners are
    observed. scikit-image (0.25) marches the cube with origin ``(i, j, k)`` when
    ``mask[i + 1, j + 1, k + 1]`` holds, whatever the other corners: a cube between the
    negative band behind a wall and unobserved space (filled as free) would otherwise make a
    phantom surface there (a third of the vertices of a fused box room)."""
    o = observed
    whole = np.ones(tuple(n - 1 for n in o.shape), bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                whole &= o[i : o.shape[0] - 1 + i, j : o.shape[1] - 1 + j, k : o.shape[2] - 1 + k]
    mask = np.zeros_like(o)
    mask[1:, 1:, 1:] = whole
    return mask


def finish_blocks(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    grid: mb.Grid,
    out: dict,
    seen_fn: Callable[[torch.Tensor, float], torch.Tensor] | None,
    prior_first: bool = False,
) -> None:
    """Blended colour of every new vertex (one query); faces with an unseen vertex dropped.

    ``prior_first``: the blocks were marched on the prior alone; each vertex is then moved onto
    the zero set of prior + network (``newton_offsets``). Colours, offsets and the seen mask
    come back from the device in one read (issue 17)."""
    parts = [b for b in out.values() if len(b.verts_idx)]
    if not parts:
        return
    p_W = torch.from_numpy(np.concatenate([b.verts_idx for b in parts]) * grid.voxel_m).float()
    p_W = upload(p_W, torch.device(bank.device))  # once for the colour, gradient and seen mask
    # one neighbour search for the blend and the prior's gradient (the host's kernels)
    on_host = p_W.device.type == "cpu" and not index.searches_on_device()
    near = nearest_fields(bank, index, p_W.numpy(), cfg) if on_host else None
    full = blend(bank, index, p_W, cfg, with_color=True, coherent=True, neighbours=near)
    cols = [color_uint8(full.rgb).float()]  # whole numbers 0..255: exact in float32
    if prior_first:
        cols.append(newton_offsets(bank, index, cfg, p_W, full, grid.voxel_m, near))
    if seen_fn is not None:
        cols.append(seen_fn(p_W, float(bank.truncation_m)).float()[:, None])
    host = read_back(torch.cat(cols, 1))
    rgb = host[:, :3].astype(np.uint8)
    offsets = np.ascontiguousarray(host[:, 3:6]) if prior_first else None
    seen = None if seen_fn is None else host[:, -1] > 0.5
    start = 0
    for b in parts:
        n = len(b.verts_idx)
        b.colors = rgb[start : start + n]
        if offsets is not None:
            b.offsets_m = offsets[start : start + n]
        if seen is not None:
            drop_unseen(b, seen[start : start + n])
        start += n


def newton_offsets(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    p_W: torch.Tensor,
    full: Any,
    voxel_m: float,
    neighbours: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """float32 ``[V, 3]`` on the device: one Newton step from vertices on the prior's zero set
    onto the zero set of prior + network, along the prior's gradient
    (``mesh_prior.prior_gradient``); at most one voxel, zero where unobserved."""
    grad = prior_gradient(bank, index, cfg, p_W, 0.1 * voxel_m, neighbours)  # [V, 3] per m
    g2 = (grad * grad).sum(1, keepdim=True).clamp_min(1e-12)
    step = -full.s[:, None] * grad / g2
    norm = torch.linalg.vector_norm(step, dim=1, keepdim=True)
    step = step * (voxel_m / norm.clamp_min(1e-12)).clamp(max=1.0)
    ok = full.observed[:, None] & torch.isfinite(step).all(1, keepdim=True)
    return torch.where(ok, step, 0.0).float()


def drop_unseen(block: Block, seen: np.ndarray) -> None:
    """Keep the faces whose three vertices were seen, and the vertices they use."""
    faces = block.faces[seen[block.faces].all(1)]
    used = np.zeros(len(block.verts_idx), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    block.verts_idx, block.colors = block.verts_idx[used], block.colors[used]
    if block.offsets_m is not None:
        block.offsets_m = block.offsets_m[used]
    block.faces = remap[faces]
    block.geometry = new_geometry_id()  # other triangles now


def _edge_keys(verts_idx: np.ndarray) -> np.ndarray:
    """[V, 4] int64 key of the lattice edge (or lattice point) each vertex lies on."""
    near = np.round(verts_idx)
    is_int = np.abs(verts_idx - near) < 1e-4
    base = np.where(is_int, near, np.floor(verts_idx)).astype(np.int64)
    code = (~is_int).astype(np.int64) @ np.array([1, 2, 4], np.int64)
    return np.concatenate([base, code[:, None]], 1)


def weld(
    blocks: list[Block], plan: WeldPlan | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, WeldPlan]:
    """Concatenate block meshes and merge vertices that lie on the same lattice edge.

    Args:
        blocks: The blocks, in a fixed order.
        plan: The weld of an earlier call; reused when the blocks' triangles are the same
            (``Block.geometry``), so that only the offsets and colours are gathered again.

    Returns:
        Lattice coordinates ``[V, 3]``, faces, colours and refinement offsets (metres) of the
        welded vertices, and the plan.
    """
    blocks = [b for b in blocks if len(b.faces)]
    geometry = tuple(b.geometry for b in blocks)
    if plan is None or plan.geometry != geometry or not all(geometry):
        plan = _plan(blocks, geometry)
    if not blocks:
        e = np.empty((0, 3), np.float32)
        return plan.verts_idx, plan.faces, np.empty((0, 3), np.uint8), e, plan
    colors = np.concatenate([b.colors for b in blocks])
    offsets = np.concatenate(
        [
            b.offsets_m if b.offsets_m is not None else np.zeros((len(b.verts_idx), 3), np.float32)
            for b in blocks
        ]
    )
    return plan.verts_idx, plan.faces, colors[plan.first], offsets[plan.first], plan


def _plan(blocks: list[Block], geometry: tuple) -> WeldPlan:
    if not blocks:
        none = np.empty(0, np.int64)
        return WeldPlan(geometry, np.empty((0, 3)), np.empty((0, 3), np.int64), none, none)
    offsets = np.cumsum([0] + [len(b.verts_idx) for b in blocks])
    verts = np.concatenate([b.verts_idx for b in blocks])
    faces = np.concatenate([b.faces + o for b, o in zip(blocks, offsets[:-1], strict=True)])
    keys = _edge_keys(verts)
    lo = keys[:, :3].min(0)
    extent = keys[:, :3].max(0) - lo + 1
    flat = mb.encode(keys[:, :3], lo, extent) * 8 + keys[:, 3]
    _, first, inverse = np.unique(flat, return_index=True, return_inverse=True)
    faces = inverse.reshape(-1)[faces]
    good = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    origin = np.repeat(np.arange(len(blocks)), [len(b.faces) for b in blocks])[good]
    return WeldPlan(geometry, verts[first], faces[good], first, origin)


def crop(
    vertices_W: np.ndarray,
    faces: np.ndarray,
    colors: np.ndarray,
    box: np.ndarray,
    face_data: np.ndarray | None = None,
) -> tuple[np.ndarray, ...]:
    """Drop faces with a vertex outside the box and the vertices no face uses (and the
    dropped faces' rows of ``face_data``, returned fourth when given)."""
    inside = np.all((vertices_W >= box[0]) & (vertices_W <= box[1]), 1)
    keep = inside[faces].all(1)
    faces = faces[keep]
    used = np.zeros(len(vertices_W), bool)
    used[faces.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    out = (vertices_W[used], remap[faces], colors[used])
    return out if face_data is None else (*out, face_data[keep])


def mesh_to_bytes(mesh: MeshResult, fmt: str = "ply") -> bytes:
    """Serialise a mesh as binary PLY or GLB (trimesh), vertex colours included."""
    import trimesh

    if fmt not in ("ply", "glb"):
        raise ValueError(f"unsupported mesh format {fmt!r}; use 'ply' or 'glb'")
    alpha = np.full((len(mesh.colors), 1), 255, np.uint8)
    colors = np.concatenate([mesh.colors, alpha], 1) if len(mesh.colors) else None
    tm = trimesh.Trimesh(
        vertices=mesh.vertices_W, faces=mesh.faces, vertex_colors=colors, process=False
    )
    return tm.export(file_type=fmt)
