"""The mesh cache (``queries.mesh_cache``) on a box room mapped with the prior: a repeated mesh
reuses every block, training refines only near the fields that trained enough, a new keyframe
marches only where it changed the priors, and the changed-region mesh since a version holds
exactly the triangles the whole mesh has in those blocks."""

from __future__ import annotations

import numpy as np
import torch
from qboxroom import render_keyframes
from test_prior_room import make_mapper

from ngm_service.core.types import Keyframe
from ngm_service.engine.mapper import Mapper

VOXEL_M = 0.04


def _room(n: int = 8, **query: object) -> tuple[Mapper, list[Keyframe]]:
    mapper = make_mapper(**query)
    keyframes = render_keyframes(12, 96, 72)
    for kf in keyframes[:n]:
        mapper.add_keyframe(kf)
    return mapper, keyframes


def _triangles(vertices: np.ndarray, faces: np.ndarray) -> set[tuple]:
    return {tuple(np.round(np.sort(vertices[f], axis=0).ravel(), 5)) for f in faces}


def _per_block(mapper: Mapper, mesh) -> dict[tuple, set]:
    """The triangles of a whole mesh by the block they came from (the cache's weld)."""
    keys = [k for k in sorted(mapper.mesh_cache.blocks) if len(mapper.mesh_cache.blocks[k].faces)]
    origin = mapper.mesh_cache.weld_plan.face_block
    out: dict[tuple, set] = {}
    for j, key in enumerate(keys):
        out[key] = _triangles(mesh.vertices_W, mesh.faces[origin == j])
    return out


def test_a_repeated_mesh_reuses_every_block_and_is_the_same() -> None:
    mapper, _ = _room()
    first = mapper.mesh(VOXEL_M)
    again = mapper.mesh(VOXEL_M)
    st = mapper.mesh_cache.last_stats
    assert st.computed_blocks == st.refined_blocks == 0 and st.reused_blocks > 0
    assert np.array_equal(first.vertices_W, again.vertices_W)
    assert np.array_equal(first.faces, again.faces)


def test_training_refines_the_blocks_near_fields_that_trained_enough() -> None:
    mapper, _ = _room(mesh_refine_steps=3)
    before = mapper.mesh(VOXEL_M)
    field = int(mapper.bank.alive_ids()[0])
    mapper.mesh_cache.mark_trained([field, field])  # two steps: under mesh_refine_steps
    mapper.mesh(VOXEL_M)
    assert mapper.mesh_cache.last_stats.refined_blocks == 0
    mapper.bank.params["b2"][field, 3] = -0.2  # its residual moved the zero set
    mapper.bank.iterations[field] = 3
    mapper.mesh_cache.mark_trained([field])  # the third step
    after = mapper.mesh(VOXEL_M)
    st = mapper.mesh_cache.last_stats
    assert st.refined_blocks > 0 and st.computed_blocks == 0 and st.reused_blocks > 0
    assert np.array_equal(after.faces, before.faces), "refining keeps the triangles"
    moved = np.linalg.norm(after.vertices_W - before.vertices_W, axis=1)
    assert moved.max() > 0.005 and np.median(moved) == 0.0  # near that field only


def test_a_new_keyframe_marches_only_where_it_changed_the_priors() -> None:
    mapper, keyframes = _room()
    mapper.mesh(VOXEL_M)
    blocks = len(mapper.mesh_cache.blocks)
    version = mapper.map_version
    mapper.add_keyframe(keyframes[8])
    region = mapper.mesh(VOXEL_M, since_version=version)
    st = mapper.mesh_cache.last_stats
    assert 0 < st.computed_blocks < blocks and st.reused_blocks > 0
    assert region.region_blocks is not None and region.block_size_m > 0
    assert len(region.region_blocks) >= st.computed_blocks - 1
    assert len(region.face_blocks) == len(region.faces)
    full = mapper.mesh(VOXEL_M)  # nothing changed since: the same blocks
    assert full.region_blocks is None
    per_block = _per_block(mapper, full)
    rows = [tuple(b) for b in region.region_blocks.tolist()]
    for row, key in enumerate(rows):
        got = _triangles(region.vertices_W, region.faces[region.face_blocks == row])
        assert got == per_block.get(key, set()), f"block {key} differs from the whole mesh"
    assert sum(len(per_block.get(k, ())) for k in rows) == len(region.faces)


def test_changes_since_the_latest_version_are_none_and_a_cleared_cache_sends_all() -> None:
    mapper, keyframes = _room()
    first = mapper.mesh(VOXEL_M)
    nothing = mapper.mesh(VOXEL_M, since_version=first.map_version)
    assert nothing.region_blocks is not None and len(nothing.region_blocks) == 0
    assert len(nothing.faces) == 0
    mapper.add_keyframe(keyframes[8])
    mapper.mesh(VOXEL_M * 1.5)  # other settings: the cache starts again, after a change
    whole = mapper.mesh(VOXEL_M, since_version=first.map_version)
    assert whole.region_blocks is None and len(whole.faces) > 0, "it cannot tell: all of it"


def test_moved_fields_report_the_blocks_they_left() -> None:
    from ngm_service.core.types import GraphUpdate

    mapper, keyframes = _room()
    mapper.mesh(VOXEL_M)
    version = mapper.map_version
    kid = keyframes[0].keyframe_id
    T = mapper.store.pose(kid).copy()
    T[:3, 3] += np.array([1.5, 0.0, 0.0])  # its fields move 1.5 m
    mapper.apply_graph_update(GraphUpdate(seq=1, poses_W_C={kid: T}))
    while mapper.maintain_prior(8):
        pass
    region = mapper.mesh(VOXEL_M, since_version=version)
    assert region.region_blocks is not None
    empty = set(range(len(region.region_blocks))) - set(region.face_blocks.tolist())
    assert empty, "the blocks the fields left are listed, with no triangles"
    assert torch.is_tensor(mapper.bank.T_W_F)
