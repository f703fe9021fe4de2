"""The paper's mesh metrics: accuracy, completion, their ratios and F1 (digest §15.1).

Pipeline of :func:`evaluate_mesh`: load both meshes; cull the GT (see ``culling``); optionally
align the prediction to the culled GT by point-to-plane ICP; cull the prediction with the GT's
poses and bounds; sample ``samples`` points uniformly on each culled surface (trimesh, seeded,
an independent stream per mesh); nearest-neighbour distances both ways (scipy cKDTree):

* accuracy: prediction samples -> GT samples; completion: GT samples -> prediction samples;
* ``*_cm`` means and ``*_median_cm`` medians in centimetres;
* ``*_ratio_<d>cm``: fraction of distances strictly below d; ``f1_<d>cm`` is their harmonic
  mean. Ratios and F1 are fractions in [0, 1].

At 200,000 samples the 1 cm figures have a sampling floor (a Replica mesh scores 35-55 % at 1 cm
against itself); quote 1 cm figures at 2,000,000 samples.
"""

from __future__ import annotations

import numpy as np

from ngm_service.datasets.types import Intrinsics

METRIC_KEYS = (
    "acc_cm",
    "comp_cm",
    "acc_median_cm",
    "comp_median_cm",
    "acc_ratio_5cm",
    "comp_ratio_5cm",
    "f1_5cm",
    "acc_ratio_1cm",
    "comp_ratio_1cm",
    "f1_1cm",
)


def sample_surface(mesh, count: int, rng: np.random.Generator) -> np.ndarray:
    """``count`` area-uniform points on ``mesh`` (``[count, 3]``); empty for an empty mesh."""
    import trimesh

    if len(mesh.faces) == 0 or float(mesh.area) <= 0.0:
        return np.zeros((0, 3))
    pts, _ = trimesh.sample.sample_surface(mesh, int(count), seed=rng)
    return np.asarray(pts, dtype=np.float64)


def nn_distances(query: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Distance from every query point to its nearest reference point (metres)."""
    from scipy.spatial import cKDTree

    if len(reference) == 0:
        return np.full(len(query), np.inf)
    return cKDTree(reference).query(query, k=1, workers=-1)[0]


def metrics_from_distances(d_acc: np.ndarray, d_comp: np.ndarray) -> dict[str, float]:
    """The metric dict from accuracy (pred -> GT) and completion (GT -> pred) distances (m)."""
    out: dict[str, float] = {}
    for name, d in (("acc", d_acc), ("comp", d_comp)):
        out[f"{name}_cm"] = float(np.mean(d) * 100.0) if len(d) else float("nan")
        out[f"{name}_median_cm"] = float(np.median(d) * 100.0) if len(d) else float("nan")
    for thr_cm in (5, 1):
        p = float(np.mean(d_acc < thr_cm / 100.0)) if len(d_acc) else 0.0
        r = float(np.mean(d_comp < thr_cm / 100.0)) if len(d_comp) else 0.0
        out[f"acc_ratio_{thr_cm}cm"] = p
        out[f"comp_ratio_{thr_cm}cm"] = r
        out[f"f1_{thr_cm}cm"] = 0.0 if p + r == 0 else 2 * p * r / (p + r)
    return {k: out[k] for k in METRIC_KEYS}


def evaluate_mesh(
    pred,
    gt,
    *,
    trajectory_W_C: np.ndarray | None = None,
    intrinsics: Intrinsics | None = None,
    cull: bool = True,
    align: bool = False,
    samples: int = 200_000,
    seed: int = 0,
) -> dict[str, float]:
    """Evaluate a predicted mesh against the GT mesh with the paper's protocol.

    Args:
        pred: Predicted mesh (path or ``trimesh.Trimesh``), in the GT world frame.
        gt: Ground-truth mesh (path or ``trimesh.Trimesh``).
        trajectory_W_C: GT camera-to-world poses ``[N, 4, 4]`` for frustum/occlusion culling;
            None culls by the GT mesh's bounding box (+-2 cm) only.
        intrinsics: GT camera; required with ``trajectory_W_C``.
        cull: False skips culling (and subdivision) entirely.
        align: Point-to-plane ICP of the prediction onto the culled GT first.
        samples: Surface samples per mesh.
        seed: Seed of the sampling (deterministic).

    Returns:
        ``{acc_cm, comp_cm, acc_median_cm, comp_median_cm, acc_ratio_5cm, comp_ratio_5cm,
        f1_5cm, acc_ratio_1cm, comp_ratio_1cm, f1_1cm}``. An empty prediction gives NaN
        accuracy, infinite completion and zero ratios.
    """
    from ngm_service.eval.culling import cull_mesh
    from ngm_service.eval.io import load_mesh

    if trajectory_W_C is not None and intrinsics is None:
        raise ValueError("a trajectory needs intrinsics")
    pred_mesh, gt_mesh = load_mesh(pred), load_mesh(gt)
    poses = None if trajectory_W_C is None else np.asarray(trajectory_W_C, dtype=np.float64)
    bounds = None
    if cull:
        gt_mesh, bounds = cull_mesh(gt_mesh, poses, intrinsics)
    if align:
        pred_mesh = _aligned(pred_mesh, gt_mesh, seed)
    if cull:
        pred_mesh, _ = cull_mesh(pred_mesh, poses, intrinsics, bounds=bounds)
    rng_gt, rng_pred = np.random.default_rng(seed).spawn(2)
    p_gt = sample_surface(gt_mesh, samples, rng_gt)
    p_pred = sample_surface(pred_mesh, samples, rng_pred)
    if len(p_gt) == 0:
        raise ValueError("the ground-truth mesh is empty (after culling)")
    if len(p_pred) == 0:
        out = metrics_from_distances(np.zeros(0), np.full(len(p_gt), np.inf))
        out["comp_cm"] = out["comp_median_cm"] = float("inf")
        return out
    return metrics_from_distances(nn_distances(p_pred, p_gt), nn_distances(p_gt, p_pred))


def _aligned(pred_mesh, gt_mesh, seed: int, max_points: int = 200_000):
    """``pred_mesh`` moved by point-to-plane ICP onto ``gt_mesh``'s vertices and normals."""
    import trimesh

    from ngm_service.eval.align import icp_point_to_plane

    src = np.asarray(pred_mesh.vertices)
    if len(src) > max_points:
        src = src[np.random.default_rng(seed).choice(len(src), max_points, replace=False)]
    T = icp_point_to_plane(src, np.asarray(gt_mesh.vertices), np.asarray(gt_mesh.vertex_normals))
    moved = np.asarray(pred_mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    return trimesh.Trimesh(moved, np.asarray(pred_mesh.faces), process=False)
