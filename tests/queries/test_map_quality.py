"""The map's claims on a scene small enough for CI, with the ``cpu`` profile's method (prior on,
network residual trained): F1 of the mesh against the GT surface, colour, SDF on both sides of
the walls; and a loop closure that brings a drifted map back to the GT-pose map.

Thresholds are set from measurement with margin (measured values in the comments); each run
is independent (its own mapper, its own keyframes)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from qboxroom import (
    ROOM_MAX,
    ROOM_MIN,
    camera,
    points_on_walls,
    poses,
    render_keyframes,
    room_sdf,
    wall_color,
)

from ngm_service.config import load_settings
from ngm_service.core.types import GraphUpdate, Keyframe
from ngm_service.engine.mapper import Mapper
from ngm_service.eval.metrics import evaluate_mesh

N_KF, W, H, STEPS = 12, 96, 72, 40


def _mapper() -> Mapper:
    settings = load_settings("cpu", device="cpu", torch_threads=2)
    enc = settings.map.encoding.model_copy(update={"compile": "off"})
    settings = settings.model_copy(
        update={"map": settings.map.model_copy(update={"encoding": enc})}
    )
    return Mapper.from_settings(settings)


def _gt_box() -> trimesh.Trimesh:
    box = trimesh.creation.box(extents=ROOM_MAX - ROOM_MIN)
    box.apply_translation((ROOM_MAX + ROOM_MIN) / 2)
    return box


def _f1(mapper: Mapper) -> dict[str, float]:
    mesh = mapper.mesh(0.03)
    pred = trimesh.Trimesh(mesh.vertices_W, mesh.faces, process=False)
    k = camera(W, H)
    from ngm_service.datasets.types import Intrinsics

    intr = Intrinsics(k.fx, k.fy, k.cx, k.cy, k.width, k.height)
    return evaluate_mesh(
        pred, _gt_box(), trajectory_W_C=np.stack(poses(N_KF)), intrinsics=intr, samples=50_000
    )


def _map(keyframes: list[Keyframe], steps: int) -> Mapper:
    torch.manual_seed(0)
    mapper = _mapper()
    for kf in keyframes:
        mapper.add_keyframe(kf)
        for _ in range(steps):
            mapper.train_step()
    return mapper


@pytest.fixture(scope="module")
def trained() -> Mapper:
    return _map(render_keyframes(N_KF, W, H), STEPS // 10)


def test_map_quality_f1_of_the_trained_room(trained: Mapper) -> None:
    m = _f1(trained)
    assert m["f1_5cm"] > 0.95, m  # measured 0.999
    assert m["acc_cm"] < 2.0 and m["comp_cm"] < 2.0, m  # measured 1.04, 1.09


def test_map_quality_colour_on_the_walls(trained: Mapper) -> None:
    p = points_on_walls(20000, 0.005, seed=3)
    res = trained.sdf(p.astype(np.float32), with_color=True)
    ok = res.observed
    assert ok.mean() > 0.4
    err = np.abs(res.color[ok].astype(float) - wall_color(p)[ok])
    assert np.median(err) < 5 and np.quantile(err, 0.9) < 15  # of 255


def test_map_quality_sdf_within_tau_on_both_sides(trained: Mapper) -> None:
    tau = float(trained.bank.truncation_m)
    rng = np.random.default_rng(4)
    p = rng.uniform(ROOM_MIN - 0.08, ROOM_MAX + 0.08, (40000, 3))
    truth = room_sdf(p)
    res = trained.sdf(p.astype(np.float32))
    front = res.observed & (truth > 0.01) & (truth < 0.08)
    back = res.observed & (truth < -0.01) & (truth > -0.08)
    assert front.sum() > 1000 and back.sum() > 1000
    for band in (front, back):
        err = np.abs(res.sdf_m[band] - truth[band])
        assert np.quantile(err, 0.9) < 0.35 * tau  # projective TSDF overestimates at angles
    assert np.mean(res.sdf_m[front] > 0) > 0.99 and np.mean(res.sdf_m[back] < 0) > 0.97


def _drifted(keyframes: list[Keyframe]) -> list[Keyframe]:
    """Odometry-like drift growing along the sequence: up to 25 cm and 8 degrees of yaw."""
    out = []
    for i, kf in enumerate(keyframes):
        a = i / (len(keyframes) - 1)
        yaw = np.deg2rad(8.0) * a
        D = np.eye(4)
        D[:2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        D[:3, 3] = a * np.array([0.20, -0.12, 0.05])
        out.append(Keyframe(kf.keyframe_id, kf.timestamp_s, kf.rgb, kf.depth_m,
                            kf.intrinsics, D @ kf.T_W_C))  # fmt: skip
    return out


def test_loop_closure_quality_update_recovers_the_gt_pose_map() -> None:
    gt_kfs = render_keyframes(N_KF, W, H)
    f1_gt = _f1(_map(gt_kfs, 2))["f1_5cm"]  # an independent run at GT poses
    drifted = _map(_drifted(gt_kfs), 2)
    f1_drift = _f1(drifted)["f1_5cm"]
    res = drifted.apply_graph_update(GraphUpdate(1, {kf.keyframe_id: kf.T_W_C for kf in gt_kfs}))
    assert len(res.fields_moved) > 0
    while drifted.prior_stale:  # as the engine does before training and meshing go on
        drifted.maintain_prior(8)
    f1_after = _f1(drifted)["f1_5cm"]
    # measured: GT 0.999, drifted 0.62, after the update 0.999
    assert f1_after > f1_drift + 0.15, (f1_drift, f1_after)
    assert f1_after >= 0.95 * f1_gt, (f1_gt, f1_after)
