"""What ``ngm-service demo`` runs: the plan (scene, simulated SLAM, training budget), its
timeline, the service settings it runs under, and how far the loop keyframe drifted.

Why the closure comes before the end of the loop (``FULL.loop_frame``): fields move rigidly
with their keyframes when the graph changes, but a field that was trained from keyframes whose
relative pose was wrong (the start room seen again through drifted poses) keeps the doubled
surface it learnt. A real SLAM system closes the loop soon after it recognises the place, and
the keyframes that follow, at corrected poses, retrain those fields. docs/demo.md has the
measurements (closure at the very end: after / GT F1 0.86-0.96, depending on the drift).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ngm_service.config import NgmSettings


@dataclass(frozen=True)
class DemoPlan:
    """Size of the demo run: the scene, the simulated SLAM and the training budget."""

    spec: str
    """Dataset spec of the scene."""
    keyframe_every: int
    """A keyframe every this many frames."""
    iterations_per_keyframe: int | None
    """Lockstep training steps per keyframe (None: the profile's ``iterations_per_frame``)."""
    voxel_size_m: float
    """Mesh voxel size."""
    render_size: tuple[int, int]
    """Width, height of the rendered view."""
    eval_samples: int
    """Surface samples per mesh in the evaluation."""
    drift_trans_m_per_m: float = 0.02
    """Odometry translation drift (``SlamSimConfig``)."""
    drift_yaw_deg_per_m: float = 0.5
    """Odometry yaw drift (``SlamSimConfig``)."""
    loop_frame: int | None = None
    """Frame of the loop closure (None: the last frame of a whole-lap scene)."""
    drift_seed: int = 0
    """Seed of the drift random walks (``SlamSimConfig.seed``)."""
    training: dict[str, Any] = field(default_factory=dict)
    """Overrides of the profile's ``training`` settings."""
    tiny: bool = False
    """Shrink the training budget and skip torch.compile (test-size runs)."""


FULL = DemoPlan(
    "synthetic:apartment?rooms=2&frames=120&width=320&height=240",
    keyframe_every=6,
    iterations_per_keyframe=16,
    voxel_size_m=0.05,
    render_size=(160, 120),
    eval_samples=100_000,
    drift_trans_m_per_m=0.03,
    drift_yaw_deg_per_m=1.0,
    loop_frame=90,
    drift_seed=1,
    training={"fields_per_step": 32, "rays_per_field": 64, "learning_rate": 1e-2},
)
"""The README's demo."""
QUICK = DemoPlan(
    "synthetic:room?frames=28&width=64&height=48",
    keyframe_every=4,
    iterations_per_keyframe=None,
    voxel_size_m=0.25,
    render_size=(32, 24),
    eval_samples=20_000,
    tiny=True,
)
"""A seconds-long run for the tests."""


def timeline_for(plan: DemoPlan) -> tuple[Any, Any]:
    """The plan's dataset and its simulated SLAM timeline (drifted keyframes, one closure)."""
    from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam

    dataset = open_dataset(plan.spec)
    cfg = SlamSimConfig(
        keyframe_every=plan.keyframe_every,
        drift_trans_m_per_m=plan.drift_trans_m_per_m,
        drift_yaw_deg_per_m=plan.drift_yaw_deg_per_m,
        loop_frame=plan.loop_frame,
        seed=plan.drift_seed,
    )
    return dataset, simulate_slam(dataset, cfg)


def demo_settings(settings: NgmSettings, map_id: str, plan: DemoPlan) -> NgmSettings:
    """``settings`` with the plan's training budget, lockstep, no data dir, and an embedded
    router on a free loopback port serving ``map_id``."""
    update = _tiny(settings) if plan.tiny else {}
    training = dict(plan.training)
    if plan.iterations_per_keyframe is not None:
        training["iterations_per_frame"] = plan.iterations_per_keyframe
    if training:
        base = update.get("training", settings.training)
        update["training"] = type(base).model_validate({**base.model_dump(), **training})
    transport = settings.transport.model_copy(
        update={"mode": "router", "listen": ["tcp/127.0.0.1:0"], "connect": [], "map_id": map_id}
    )
    engine = settings.engine.model_copy(update={"mode": "lockstep"})
    storage = settings.storage.model_copy(update={"data_dir": None})
    update.update(transport=transport, engine=engine, storage=storage)
    return settings.model_copy(update=update)


def _tiny(settings: NgmSettings) -> dict[str, Any]:
    training = settings.training.model_copy(
        update={"fields_per_step": 2, "rays_per_field": 64, "iterations_per_frame": 2}
    )
    encoding = settings.map.encoding.model_copy(update={"compile": "off", "kind": "hashgrid"})
    return {"training": training, "map": settings.map.model_copy(update={"encoding": encoding})}


def drift_at_closure(timeline: Any) -> dict[str, float]:
    """How far off the loop keyframe was when it was inserted (before its graph update).

    ``point_2m_error_m`` is the displacement of the point 2 m in front of its camera: the
    misplacement of what that keyframe saw, position and yaw error together.
    """
    import numpy as np

    if not timeline.graph_updates:
        return {}
    kfs = timeline.keyframes
    # The loop keyframe is the last one inserted before the first graph update.
    seq = [type(e).__name__ for e in timeline.iter_events(load_frames=False)]
    n_before = seq[: seq.index("GraphUpdateEvent")].count("KeyframeEvent")
    D, G = kfs.T_W_C_inserted[n_before - 1], kfs.T_W_C_gt[n_before - 1]
    p_C = np.array([0.0, 0.0, 2.0])
    err = (D[:3, :3] @ p_C + D[:3, 3]) - (G[:3, :3] @ p_C + G[:3, 3])
    cos = np.clip((np.trace(D[:3, :3].T @ G[:3, :3]) - 1) / 2, -1.0, 1.0)
    return {
        "loop_keyframe": int(kfs.ids[n_before - 1]),
        "position_error_m": float(np.linalg.norm(D[:3, 3] - G[:3, 3])),
        "rotation_error_deg": float(np.degrees(np.arccos(cos))),
        "point_2m_error_m": float(np.linalg.norm(err)),
    }
