"""Accuracy / completion / F1 on cases with known answers."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from ngm_service.eval import METRIC_KEYS, evaluate_mesh, metrics_from_distances


def _square(z: float, size: float = 2.0) -> trimesh.Trimesh:
    h = size / 2
    v = np.array([[-h, -h, z], [h, -h, z], [h, h, z], [-h, h, z]], dtype=float)
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


@pytest.fixture(scope="module")
def room() -> trimesh.Trimesh:
    from ngm_service.datasets.synthetic import make_scene

    return make_scene("room", seed=0).mesh


def test_a_mesh_against_itself_scores_f1_one() -> None:
    room = trimesh.creation.box(extents=(3.0, 2.5, 2.4))
    table = trimesh.creation.box(extents=(1.0, 0.6, 0.75))
    table.apply_translation((0.5, 0.2, -0.8))
    mesh = trimesh.util.concatenate([room, table])  # about 44 m^2
    m = evaluate_mesh(mesh, mesh, samples=100_000, seed=1)
    assert tuple(m) == METRIC_KEYS
    assert m["f1_5cm"] == 1.0 and m["acc_ratio_5cm"] == 1.0 and m["comp_ratio_5cm"] == 1.0
    assert 0.0 < m["f1_1cm"] < 1.0  # the 1 cm sampling floor: independent samples per mesh
    assert all(isinstance(v, float) for v in m.values())
    assert m["acc_cm"] < 2.0 and m["comp_median_cm"] < 2.0


def test_a_shifted_mesh_fails_at_one_centimetre(room) -> None:
    shifted = room.copy()
    shifted.apply_translation(np.array([1.0, 1.0, 1.0]) / np.sqrt(3) * 0.10)  # 10 cm
    m = evaluate_mesh(shifted, room, cull=False, samples=50_000)
    assert m["f1_1cm"] < 0.05
    assert 5.0 < m["acc_median_cm"] < 7.0  # every axis-aligned face moved 5.8 cm along its normal


def test_two_parallel_planes_three_centimetres_apart() -> None:
    m = evaluate_mesh(_square(0.03), _square(0.0), cull=False, samples=200_000)
    assert m["acc_ratio_5cm"] == m["comp_ratio_5cm"] == m["f1_5cm"] == 1.0
    assert m["acc_ratio_1cm"] == m["comp_ratio_1cm"] == m["f1_1cm"] == 0.0
    assert 3.0 <= m["acc_cm"] < 3.05 and 3.0 <= m["comp_median_cm"] < 3.05


def test_f1_is_the_harmonic_mean_of_the_ratios() -> None:
    d_acc = np.array([0.001, 0.002, 0.2, 0.3])  # precision at 5 cm: 0.5
    d_comp = np.array([0.001, 0.002, 0.003, 0.3])  # recall at 5 cm: 0.75
    m = metrics_from_distances(d_acc, d_comp)
    assert m["acc_ratio_5cm"] == 0.5 and m["comp_ratio_5cm"] == 0.75
    assert m["f1_5cm"] == pytest.approx(2 * 0.5 * 0.75 / 1.25)
    assert m["acc_cm"] == pytest.approx(100 * d_acc.mean())
    assert m["comp_median_cm"] == pytest.approx(0.25)


def test_deterministic_by_seed_and_paths_work(tmp_path, room) -> None:
    path = tmp_path / "room.ply"
    room.export(path)
    a = evaluate_mesh(str(path), str(path), samples=20_000, seed=3)
    b = evaluate_mesh(path, trimesh.load(path, process=False), samples=20_000, seed=3)
    c = evaluate_mesh(path, path, samples=20_000, seed=4)
    assert a == b and a != c


def test_an_empty_prediction_scores_zero() -> None:
    far = _square(50.0, size=1.0)  # entirely outside the GT bounds: culled away
    m = evaluate_mesh(far, _square(0.0), samples=5_000)
    assert m["f1_5cm"] == 0.0 and m["comp_cm"] == float("inf") and np.isnan(m["acc_cm"])
    with pytest.raises(ValueError, match="intrinsics"):
        evaluate_mesh(far, far, trajectory_W_C=np.eye(4)[None])
