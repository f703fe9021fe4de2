"""Mapper: idempotent ingest, graph updates on anchors and keyframe store, counters, state."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe
from ngm_service.engine.mapper import Mapper
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.queries.config import QueryConfig
from ngm_service.training.config import TrainingConfig

K = Intrinsics(16.0, 16.0, 15.5, 11.5, 32, 24)


def _wall_keyframe(kid: int, x_m: float = 0.0, depth_m: float = 1.5) -> Keyframe:
    T = np.eye(4)
    T[0, 3] = x_m
    rgb = np.full((24, 32, 3), 120, np.uint8)
    depth = np.full((24, 32), depth_m, np.float32)
    return Keyframe(kid, float(kid), rgb, depth, K, T)


@pytest.fixture
def mapper() -> Mapper:
    map_cfg = MapConfig(encoding=EncodingConfig(levels=4, log2_table_size=8, compile="off"))
    train_cfg = TrainingConfig(fields_per_step=2, rays_per_field=16)
    return Mapper(map_cfg, train_cfg, QueryConfig(mesh_min_iterations=0), device="cpu", seed=0)


def test_same_keyframe_twice_is_a_duplicate(mapper):
    first = mapper.add_keyframe(_wall_keyframe(7))
    assert not first.duplicate and first.keyframe_id == 7 and first.fields_added
    version, fields = mapper.map_version, mapper.status().fields
    again = mapper.add_keyframe(_wall_keyframe(7, x_m=3.0))
    assert again.duplicate and again.fields_added == ()
    assert mapper.map_version == version and mapper.status().fields == fields
    assert mapper.status().keyframes == 1
    assert mapper.observed_field_ids.numel() > 0


def test_graph_update_moves_fields_and_store_poses_once(mapper):
    mapper.add_keyframe(_wall_keyframe(1))
    mapper.add_keyframe(_wall_keyframe(2, x_m=2.5))
    centers_before = mapper.bank.centers_W()[mapper.bank.alive_ids()].clone()
    T_new = np.eye(4)
    T_new[:3, 3] = [0.0, 0.3, 0.0]
    upd = GraphUpdate(seq=5, poses_W_C={1: T_new, 99: np.eye(4)})  # 99 is unknown: ignored
    res = mapper.apply_graph_update(upd)
    assert not res.duplicate and res.seq == 5 and res.fields_moved
    moved = torch.tensor(res.fields_moved)
    delta = (
        mapper.bank.centers_W()[moved]
        - centers_before[torch.searchsorted(mapper.bank.alive_ids(), moved)]
    )
    torch.testing.assert_close(delta, torch.tensor([[0.0, 0.3, 0.0]]).expand_as(delta))
    np.testing.assert_allclose(mapper.store.pose(1), T_new)
    np.testing.assert_allclose(mapper.anchors.keyframe_pose(1), T_new)
    version = mapper.map_version
    assert mapper.apply_graph_update(upd).duplicate  # same seq again
    assert mapper.apply_graph_update(GraphUpdate(seq=4, poses_W_C={1: np.eye(4)})).duplicate
    assert mapper.map_version == version
    np.testing.assert_allclose(mapper.store.pose(1), T_new)
    assert mapper.status().last_graph_seq == 5


def test_removed_keyframe_leaves_the_store(mapper):
    mapper.add_keyframe(_wall_keyframe(1))
    mapper.add_keyframe(_wall_keyframe(2, x_m=2.5))
    res = mapper.apply_graph_update(GraphUpdate(seq=1, poses_W_C={}, removed=(2,)))
    assert not res.duplicate
    assert 2 not in mapper.store and mapper.status().keyframes == 1
    assert mapper.status().fields > 0


def test_training_queries_status_and_state_round_trip(mapper):
    assert mapper.train_step().touched_field_ids == ()  # nothing to train yet
    mapper.add_keyframe(_wall_keyframe(1))
    version = mapper.map_version
    report = mapper.train_step()
    assert report.touched_field_ids and mapper.map_version == version + 1
    st = mapper.status()
    assert st.iterations == 1 and st.keyframes == 1 and st.field_bank_mb > 0
    p = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 40.0]], np.float32)
    res = mapper.sdf(p, with_grad=True, with_color=True)
    assert res.observed.tolist() == [True, False] and res.grad.shape == (2, 3)
    view = mapper.render(np.eye(4), Intrinsics(4.0, 4.0, 3.5, 2.5, 8, 6))
    assert view.rgb.shape == (6, 8, 3) and view.depth_m.shape == (6, 8)
    mesh = mapper.mesh(0.1)
    assert mesh.vertices_W.shape[1] == 3
    state = mapper.state_dict()
    other = Mapper(mapper.map_cfg, mapper.training_cfg, mapper.query_cfg)
    other.load_state_dict(state)
    assert other.status() == mapper.status()
    np.testing.assert_array_equal(other.sdf(p).sdf_m, mapper.sdf(p).sdf_m)
    assert other.add_keyframe(_wall_keyframe(1)).duplicate
    other.reset()
    assert other.status().keyframes == 0 and other.status().fields == 0


def test_from_settings_uses_the_profile():
    from ngm_service.config import load_settings

    settings = load_settings("cpu")
    m = Mapper.from_settings(settings, "cpu")
    assert m.training_cfg == settings.training and m.query_cfg == settings.queries


def test_queries_on_an_empty_map(mapper):
    from ngm_service.queries.mesh import mesh_to_bytes

    mesh = mapper.mesh(0.1)
    assert mesh.vertices_W.shape == (0, 3) and mesh.faces.shape == (0, 3)
    assert len(mesh_to_bytes(mesh, "ply")) > 0 and len(mesh_to_bytes(mesh, "glb")) > 0
    view = mapper.render(np.eye(4), Intrinsics(4.0, 4.0, 1.5, 1.5, 4, 4))
    assert (view.depth_m == 0).all() and view.normals_W.shape == (4, 4, 3)
    res = mapper.sdf(np.zeros((2, 3), np.float32), with_grad=True, with_color=True)
    assert not res.observed.any() and (res.grad == 0).all()
    mapper.set_frame_pose(np.full((4, 4), np.nan), 0.0)  # lost tracking: ignored
