"""The paper's single-field ablation ("Ours-SF") as a configuration of the same ``Mapper``.

One monolithic field whose sphere covers the whole scene replaces the many small fields; the
trainer, losses, rendering, queries and meshing are unchanged (paper §4.4: "the same rendering,
poses, and optimization scheme ... a global monolithic field with T = 2^16").

Choices (the paper gives only T):

* Sphere: centre and half diagonal of the ground-truth mesh's bounding box, plus
  ``margin_m`` (default 1 m) so that depth seen from drifted poses still falls inside it. A point
  outside would make the ``Mapper`` instantiate a second field; :func:`check_single_field`
  turns that into an error instead of a silently different ablation.
* Encoding (default; ``permutohedral``, the paper's own encoding, is the other choice): the
  voxel hash grid (``kind: hashgrid``) with ``T = 2^16``, the levels and features
  per level of the base profile, ``hash_min_resolution = 16`` cells across the scene cube
  (Instant-NGP's coarsest level, ~1 m cells for an apartment) and ``hash_max_resolution =
  ceil(2048 R / r)``, so that the finest cell, ``2 R / max_res = 2 r / 2048 ~ 1 mm``, equals the
  finest cell of the hash grid on one of our fields of radius r (both far below the 2 cm mesh
  voxel; the table size, not the resolution, limits the detail).
* Anchor: the first keyframe (``parent_rule: creator``, so later keyframes never adopt it).
  Simulated SLAM keeps the first keyframe fixed, so a loop closure does not move the field at
  all and the map must be retrained with the corrected poses.
* Budget: ``ngm-bench loop`` gives it, by default, the training seconds per keyframe that the
  multi-field map spent (its steps cost more: one 2^16 table, 8 corners per level), or the
  same steps (``--sf-budget steps``).
* Training: the same losses, optimizer and samples per ray, and the same rays per step as the
  multi-field map (``fields_per_step`` 1, ``rays_per_field`` = base ``fields_per_step x
  rays_per_field``), so one step costs about the same number of network evaluations. Only the
  ray draw differs (:class:`SingleFieldTrainer`): the trainer's visibility test asks for a point
  of the sphere in front of the observed depth, which never holds for a sphere that contains the
  whole scene (every sphere point lies behind a wall), so the ablation would never train. Every
  camera is inside this sphere, so every pixel of every keyframe is a ray through the field:
  rays are drawn uniformly over keyframes and pixels, which is what the box sampling of
  ``training.sampling.sample_rays`` does when every keyframe sees the field with a full box.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.geometry import pixel_rays_C
from ngm_service.core.protocols import KeyframeSource
from ngm_service.rendering.rays import sphere_segments, training_samples
from ngm_service.training.keyframe_tables import KeyframeTables
from ngm_service.training.sampling import RayBatch
from ngm_service.training.trainer import Trainer

LOG2_TABLE_SIZE = 16
"""T = 2^16 (paper §4.4)."""
COARSEST_RESOLUTION = 16
"""Cells across the scene cube at the coarsest hash-grid level."""
FIELD_FINEST_RESOLUTION = 2048
"""Finest hash-grid cells across one small field's cube (``EncodingConfig`` default)."""
DEFAULT_MARGIN_M = 1.0
"""Extra sphere radius beyond the scene's half diagonal (room for drifted depth)."""


@dataclass(frozen=True)
class SceneSphere:
    """The sphere of the single field, world frame.

    Attributes:
        center_W: ``[3]`` centre, metres.
        radius_m: Radius, metres.
    """

    center_W: tuple[float, float, float]
    radius_m: float


def scene_sphere(bounds_W: np.ndarray, margin_m: float = DEFAULT_MARGIN_M) -> SceneSphere:
    """The sphere around an axis-aligned box ``[[x0, y0, z0], [x1, y1, z1]]`` plus a margin.

    Raises:
        ValueError: ``bounds_W`` is not a finite 2 x 3 box or ``margin_m`` is negative.
    """
    b = np.asarray(bounds_W, np.float64)
    if b.shape != (2, 3) or not np.isfinite(b).all() or (b[1] < b[0]).any():
        raise ValueError(f"bounds_W must be a finite [[min xyz], [max xyz]] box, got {b.tolist()}")
    if margin_m < 0:
        raise ValueError(f"margin_m must be >= 0, got {margin_m}")
    center = 0.5 * (b[0] + b[1])
    radius = 0.5 * float(np.linalg.norm(b[1] - b[0])) + float(margin_m)
    return SceneSphere(tuple(float(c) for c in center), radius)


def dataset_sphere(ds: Any, margin_m: float = DEFAULT_MARGIN_M) -> SceneSphere:
    """:func:`scene_sphere` of a dataset's ground-truth mesh bounds."""
    import trimesh

    if ds.gt_mesh_path is None:
        raise ValueError(f"{ds.name}: the single-field ablation needs the GT mesh bounds")
    mesh = trimesh.load(str(ds.gt_mesh_path), force="mesh", process=False)
    return scene_sphere(np.asarray(mesh.bounds), margin_m)


def single_field_settings(settings: Any, sphere: SceneSphere, encoding: str = "hashgrid") -> Any:
    """The base ``NgmSettings`` changed into the single-field ablation (see module doc).

    Args:
        settings: Base settings (the profile of the multi-field map).
        sphere: The field's sphere.
        encoding: ``hashgrid`` (resolutions as in the module doc) or ``permutohedral`` (the base
            lattice scales, the finest scaled by ``r / R`` so that its cell in metres is kept).
    """
    base_map, base_train = settings.map, settings.training
    scale = sphere.radius_m / base_map.field_radius_m
    if encoding == "hashgrid":
        update: dict[str, Any] = {
            "hash_min_resolution": COARSEST_RESOLUTION,
            "hash_max_resolution": math.ceil(FIELD_FINEST_RESOLUTION * scale),
        }
    elif encoding == "permutohedral":
        update = {"finest_scale": base_map.encoding.finest_scale / scale}
    else:
        raise ValueError(f"encoding must be 'hashgrid' or 'permutohedral', got {encoding!r}")
    enc = base_map.encoding.model_copy(
        update={"kind": encoding, "log2_table_size": LOG2_TABLE_SIZE, **update}
    )
    map_cfg = base_map.model_copy(
        update={
            "field_radius_m": sphere.radius_m,
            "parent_rule": "creator",
            "encoding": enc,
            "initial_capacity": 1,  # one slot: a 2^16 table per slot is ~8 MB (+ moments)
        }
    )
    training = base_train.model_copy(
        update={
            "fields_per_step": 1,
            "rays_per_field": base_train.fields_per_step * base_train.rays_per_field,
        }
    )
    return settings.model_copy(update={"map": map_cfg, "training": training})


class SingleFieldTrainer(Trainer):
    """The multi-view trainer with the ray draw of a sphere that contains every camera."""

    def sample(
        self, source: KeyframeSource, observed_field_ids: Tensor | None = None
    ) -> RayBatch | None:
        """Rays of the (single) field, uniform over keyframes and pixels; None when empty."""
        del observed_field_ids  # one field: nothing to prefer
        alive = self.bank.alive_ids()
        if alive.numel() == 0 or len(source) == 0:
            return None
        ids = alive[:1]
        return scene_rays(
            ids,
            self.bank.centers_W()[ids],
            self._keyframes.tables(source),
            self.cfg.rays_per_field,
            self.cfg.uniform_samples,
            self.cfg.depth_samples,
            self.bank.radius_m,
            self.bank.truncation_m,
            (self.map_cfg.min_depth_m, self.map_cfg.max_depth_m),
            self.generator,
        )


def scene_rays(
    field_ids: Tensor,
    centers_W: Tensor,
    tables: KeyframeTables,
    n_rays: int,
    n_uniform: int,
    n_depth: int,
    radius_m: float,
    truncation_m: float,
    depth_range_m: tuple[float, float],
    generator: torch.Generator,
) -> RayBatch:
    """``n_rays`` rays of one field ``[1]``: a uniform keyframe, a uniform pixel, its chord.

    Same points per ray as ``sample_rays`` (uniform over the chord + depth-guided).
    """
    dev = centers_W.device
    T_W_K, intr, (H, W) = tables.T_W_K, tables.intr, tables.image_hw
    shape = (1, n_rays)
    k = torch.randint(T_W_K.shape[0], shape, generator=generator, device=dev)
    px = torch.randint(W, shape, generator=generator, device=dev)
    py = torch.randint(H, shape, generator=generator, device=dev)
    d_K = pixel_rays_C(px.float(), py.float(), intr[k])
    norm = d_K.norm(dim=-1)
    T_ray = T_W_K[k]  # [1, R, 4, 4]
    d_W = (T_ray[..., :3, :3] @ (d_K / norm[..., None])[..., None])[..., 0]
    o_W = T_ray[..., :3, 3]
    near, far, hit = sphere_segments(o_W, d_W, centers_W[:, None], radius_m)
    k_flat, pyl, pxl = k.reshape(-1), py.reshape(-1), px.reshape(-1)
    l_obs = tables.depth_at(k_flat, pyl, pxl, *depth_range_m).view(shape) * norm
    rgb = tables.rgb_at(k_flat, pyl, pxl)
    l_s = training_samples(near, far, l_obs, n_uniform, n_depth, truncation_m, generator)
    p_W = o_W[:, :, None] + l_s[..., None] * d_W[:, :, None]
    return RayBatch(
        field_ids=field_ids,
        field_valid=torch.ones(1, dtype=torch.bool, device=dev),
        ray_valid=hit,
        near=near,
        far=far,
        l_obs=l_obs,
        z_per_l=1.0 / norm,
        rgb=rgb.view(1, n_rays, 3),
        l_s=l_s,
        p_W=p_W.reshape(1, -1, 3),
    )


def single_field_mapper(settings: Any, device: torch.device | str) -> Any:
    """A ``Mapper`` of :func:`single_field_settings` with a :class:`SingleFieldTrainer`."""
    from ngm_service.engine.mapper import Mapper

    mapper = Mapper.from_settings(settings, device)
    mapper.trainer = SingleFieldTrainer(
        mapper.bank, mapper.map_cfg, mapper.training_cfg, mapper.device
    )
    return mapper


def seed_single_field(
    mapper: Any, keyframe_id: int, T_W_C: np.ndarray, sphere: SceneSphere
) -> torch.Tensor:
    """Create the one field in an empty ``Mapper``, anchored to its first keyframe.

    Call before ``mapper.add_keyframe`` of that keyframe: the keyframe pose is registered with
    the anchors first, so the field's pose is stored relative to it, and the keyframe's points
    are then all covered, so the ``Mapper`` creates no field of its own.

    Returns:
        ``[1]`` long id of the field.

    Raises:
        ValueError: The mapper already holds fields.
    """
    if int(mapper.bank.alive.sum()) != 0:
        raise ValueError("seed_single_field needs an empty map")
    mapper.anchors.add_keyframe(int(keyframe_id), np.asarray(T_W_C, np.float64))
    center = torch.tensor([sphere.center_W], dtype=torch.float32)
    ids = mapper.bank.add_fields(center, [int(keyframe_id)])
    mapper.anchors.attach(ids)
    return ids


def check_single_field(mapper: Any, keyframe_id: int) -> None:
    """Raise when the map no longer holds exactly one field (the sphere was too small)."""
    n = int(mapper.bank.alive.sum())
    if n != 1:
        raise RuntimeError(
            f"single-field ablation: keyframe {keyframe_id} left {n} fields; its depth reaches "
            f"beyond the sphere of radius {mapper.bank.radius_m:.2f} m (raise margin_m)"
        )


def recovery_curve(
    train_step: Callable[[], float],
    evaluate: Callable[[], float],
    f1_start: float,
    *,
    target: float,
    first_s: float,
    cap_s: float,
    growth: float = 2.0,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Retrain after a loop closure and record F1 over training seconds until ``target``.

    Evaluations happen once the accumulated training time passes ``first_s`` (the time the
    multi-field map trained after the update, for the equal-time comparison), then
    ``first_s * growth^k``, up to ``cap_s``; mesh and evaluation time is not counted.

    Args:
        train_step: Runs one training step, returns its seconds.
        evaluate: F1 of the current map.
        f1_start: F1 right after the update (the curve's point at 0 s).
        target: F1 that counts as recovered.
        first_s: Seconds of the first evaluation (> 0; clamped to 1 ms).
        cap_s: Stop after this many training seconds.
        growth: Factor between evaluation times (> 1).
        log: Progress sink.

    Returns:
        ``curve`` ``[[s, f1], ...]`` (from ``[0, f1_start]``), ``curve_steps`` (steps at each
        point), ``f1_equal_time`` (F1 at ``first_s``; None when ``cap_s`` < ``first_s``),
        ``recover_s`` (first time at or above ``target``; None if never) and ``recovered``.
    """
    if growth <= 1.0:
        raise ValueError(f"growth must be > 1, got {growth}")
    curve, steps_at = [[0.0, float(f1_start)]], [0]
    recover_s = 0.0 if f1_start >= target else None
    f1_equal = None
    elapsed, steps, next_s = 0.0, 0, max(float(first_s), 1e-3)
    while recover_s is None or f1_equal is None:
        if next_s > cap_s:
            break
        while elapsed < next_s:
            elapsed += train_step()
            steps += 1
        f1 = float(evaluate())
        curve.append([elapsed, f1])
        steps_at.append(steps)
        if f1_equal is None:
            f1_equal = f1
        if recover_s is None and f1 >= target:
            recover_s = elapsed
        if log is not None:
            log(f"sf: recovery {elapsed:.1f} s ({steps} steps) F1 {f1:.4f} (target {target:.4f})")
        next_s *= growth
    return {
        "curve": curve,
        "curve_steps": steps_at,
        "f1_equal_time": f1_equal,
        "recover_s": recover_s,
        "recovered": recover_s is not None,
    }
