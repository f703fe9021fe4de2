"""Multi-view training samples (paper supp. "Sampling Strategy", digest §10).

Fields -> for each, the keyframes that see it (sphere points projected with the current poses,
recomputed every step) -> rays uniform in the 2-D box of the projected sphere points in a
uniformly chosen visible keyframe -> the ray's chord through the sphere -> uniform +
depth-guided points. Every field gets the same number of rays and points, so all shapes are
fixed by the configuration.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ngm_service.core.geometry import pixel_rays_C, sphere_directions, sphere_visibility
from ngm_service.core.protocols import KeyframeSource
from ngm_service.rendering.rays import sphere_segments, training_samples


@dataclass
class RayBatch:
    """Rays and sample points of one step; ``B`` fields x ``R`` rays x ``S`` samples.

    Attributes:
        field_ids: ``[B]`` field slots (padding rows repeat a real id).
        field_valid: ``[B]`` row is a real field seen by at least one keyframe.
        ray_valid: ``[B, R]`` ray meets the field's sphere (and the row is valid).
        near, far: ``[B, R]`` chord of the ray through the sphere (ray distance, metres).
        l_obs: ``[B, R]`` observed ray distance to the surface (0 = missing).
        z_per_l: ``[B, R]`` z-depth per unit of ray distance.
        rgb: ``[B, R, 3]`` observed colour in [0, 1].
        l_s: ``[B, R, S]`` sample ray distances, sorted.
        p_W: ``[B, R * S, 3]`` sample points.
    """

    field_ids: Tensor
    field_valid: Tensor
    ray_valid: Tensor
    near: Tensor
    far: Tensor
    l_obs: Tensor
    z_per_l: Tensor
    rgb: Tensor
    l_s: Tensor
    p_W: Tensor


def sample_fields(
    alive_ids: Tensor,
    observed_ids: Tensor | None,
    n_fields: int,
    observed_fraction: float,
    generator: torch.Generator,
    oversample: int = 1,
) -> tuple[Tensor, int, int]:
    """Candidate fields in preference order: observed ones first, then the others.

    Args:
        alive_ids: ``[F]`` live fields.
        observed_ids: Fields seen in the current frame (or None).
        n_fields: N_f.
        observed_fraction: Share of N_f drawn from the observed fields.
        generator: Random source.
        oversample: Candidates per wanted field, so that fields no keyframe sees can be
            replaced (:func:`choose_fields`).

    Returns:
        ``(candidates, n_observed_candidates, k_observed)``: distinct ids, the first
        ``n_observed_candidates`` of them observed, and how many observed ones N_f wants.
    """
    dev = alive_ids.device
    obs = torch.zeros(0, dtype=torch.long, device=dev)
    k_obs = 0
    if observed_ids is not None and observed_ids.numel():
        obs = observed_ids.to(dev)
        obs = obs[torch.isin(obs, alive_ids)].unique()
        k_obs = min(round(n_fields * observed_fraction), obs.numel())
        obs = obs[
            torch.randperm(obs.numel(), generator=generator, device=dev)[: k_obs * oversample]
        ]
    rest = alive_ids[~torch.isin(alive_ids, obs)]
    k = min((n_fields - k_obs) * oversample, rest.numel())
    pick = rest[torch.randperm(rest.numel(), generator=generator, device=dev)[:k]]
    return torch.cat([obs, pick]), obs.numel(), k_obs


def choose_fields(
    candidates: Tensor, n_observed: int, k_observed: int, visible: Tensor, n_fields: int
) -> Tensor:
    """Up to ``n_fields`` visible candidates: ``k_observed`` observed ones first, then any.

    Returns:
        ``[b]`` sorted ids, ``b <= n_fields``.
    """
    vis = visible.cpu()
    pos = torch.arange(candidates.numel())
    is_obs = pos < n_observed
    first = pos[is_obs & vis][:k_observed]
    others = pos[vis & ~torch.isin(pos, first)]
    others = torch.cat([others[~is_obs[others]], others[is_obs[others]]])  # fill: others first
    chosen = torch.cat([first, others])[:n_fields]
    return torch.sort(candidates[chosen.to(candidates.device)]).values


def keyframe_view(source: KeyframeSource, device: torch.device, depth_range_m: tuple[float, float]):
    """``(slots, T_W_K, intr, (H, W), depth_lookup)`` of the live keyframes, poses on ``device``.

    ``depth_lookup(k, v, u)`` returns depth on ``device`` with values outside the valid range
    set to 0 (missing); ``k`` indexes ``slots``.
    """
    slots = source.slots()
    T_W_K = source.poses_W_C(slots).to(device)
    intr = source.intrinsics(slots).to(device)
    lo, hi = depth_range_m

    def depth_lookup(k: Tensor, v: Tensor, u: Tensor) -> Tensor:
        d = source.depth_at(slots[k.cpu()], v.cpu(), u.cpu()).to(device)
        return torch.where((d > lo) & (d <= hi), d, torch.zeros_like(d))

    return slots, T_W_K, intr, source.image_hw, depth_lookup


def visible_fields(
    centers_W: Tensor,
    source: KeyframeSource,
    radius_m: float,
    dirs: Tensor,
    depth_range_m: tuple[float, float],
) -> Tensor:
    """``[B]`` bool: at least one keyframe sees the field's sphere (same test as the rays)."""
    _, T_W_K, intr, hw, lookup = keyframe_view(source, centers_W.device, depth_range_m)
    vis, *_ = sphere_visibility(centers_W, radius_m, dirs, T_W_K, intr, hw, lookup)
    return vis.any(dim=1)


def _pixel_boxes(
    u: Tensor, v: Tensor, z: Tensor, zc: Tensor, radius_m: float, hw: tuple[int, int]
) -> Tensor:
    """``[B, K, 4]`` integer boxes (u0, v0, u1, v1) of projected sphere points, in the image.

    A sphere that reaches the camera plane has an unbounded projection: use the whole image.
    """
    H, W = hw
    full = zc <= radius_m
    big = torch.finfo(u.dtype).max
    front = z > 0
    u0 = torch.where(front, u, big).amin(-1)
    v0 = torch.where(front, v, big).amin(-1)
    u1 = torch.where(front, u, -big).amax(-1)
    v1 = torch.where(front, v, -big).amax(-1)
    box = torch.stack([u0, v0, u1, v1], dim=-1)
    box = torch.where(full[..., None], torch.tensor([0.0, 0, W - 1, H - 1], device=u.device), box)
    box = torch.floor(box + 0.5)
    lim = torch.tensor([W - 1, H - 1, W - 1, H - 1], device=u.device, dtype=u.dtype)
    return torch.minimum(box.clamp_min(0), lim)


def sample_rays(
    field_ids: Tensor,
    centers_W: Tensor,
    source: KeyframeSource,
    n_fields: int,
    n_rays: int,
    n_uniform: int,
    n_depth: int,
    radius_m: float,
    truncation_m: float,
    depth_range_m: tuple[float, float],
    n_visibility: int,
    generator: torch.Generator,
    dirs: Tensor | None = None,
    ray_oversample: int = 2,
) -> RayBatch:
    """Rays and points for ``field_ids [b]`` padded to ``n_fields`` rows (see module doc).

    ``ray_oversample`` candidate pixels per ray are drawn from the boxes and the rays that meet
    the sphere are kept first, so few rays are wasted on the corners of a box.
    """
    dev = centers_W.device
    b = field_ids.numel()
    pad = torch.zeros(n_fields, dtype=torch.bool, device=dev)
    pad[:b] = True
    ids = torch.cat([field_ids, field_ids[:1].expand(n_fields - b)])
    c_W = torch.cat([centers_W, centers_W[:1].expand(n_fields - b, 3)])
    slots, T_W_K, intr, hw, depth_lookup = keyframe_view(source, dev, depth_range_m)
    if dirs is None:
        dirs = sphere_directions(n_visibility, generator if dev.type == "cpu" else None).to(dev)
    vis, u, v, z = sphere_visibility(c_W, radius_m, dirs, T_W_K, intr, hw, depth_lookup)
    vis = vis & pad[:, None]
    field_valid = vis.any(dim=1)
    zc = ((c_W[:, None] - T_W_K[None, :, :3, 3]) * T_W_K[None, :, :3, 2]).sum(-1)  # [B, K]
    boxes = _pixel_boxes(u, v, z, zc, radius_m, hw)  # [B, K, 4]
    probs = torch.where(field_valid[:, None], vis.float(), torch.ones_like(vis, dtype=torch.float))
    n_cand = n_rays * max(1, ray_oversample)
    k_ray = torch.multinomial(probs, n_cand, replacement=True, generator=generator)  # [B, R']
    box = torch.gather(boxes, 1, k_ray[..., None].expand(-1, -1, 4))  # [B, R', 4]
    r = torch.rand(n_fields, n_cand, 2, generator=generator, device=dev)
    px = torch.minimum(
        box[..., 0] + torch.floor(r[..., 0] * (box[..., 2] - box[..., 0] + 1)), box[..., 2]
    )
    py = torch.minimum(
        box[..., 1] + torch.floor(r[..., 1] * (box[..., 3] - box[..., 1] + 1)), box[..., 3]
    )
    T_ray = T_W_K[k_ray]  # [B, R', 4, 4]
    d_K = pixel_rays_C(px, py, intr[k_ray])
    norm = d_K.norm(dim=-1)
    d_W = (T_ray[..., :3, :3] @ (d_K / norm[..., None])[..., None])[..., 0]
    o_W = T_ray[..., :3, 3]
    near, far, hit = sphere_segments(o_W, d_W, c_W[:, None], radius_m)
    if n_cand > n_rays:  # keep hits first, in random order (the draw is already random)
        keep = torch.topk(hit.float() + 0.5 * r[..., 0], n_rays, dim=1).indices
        k_ray, px, py, norm, near, far, hit = (
            torch.gather(t, 1, keep) for t in (k_ray, px, py, norm, near, far, hit)
        )
        d_W, o_W = (torch.gather(t, 1, keep[..., None].expand(-1, -1, 3)) for t in (d_W, o_W))
    k_flat = k_ray.reshape(-1)
    pxl, pyl = px.long().reshape(-1), py.long().reshape(-1)
    z_obs = depth_lookup(k_flat, pyl, pxl)
    rgb = source.rgb_at(slots[k_flat.cpu()], pyl.cpu(), pxl.cpu()).to(dev)
    l_obs = z_obs.view(n_fields, n_rays) * norm
    l_s = training_samples(near, far, l_obs, n_uniform, n_depth, truncation_m, generator)
    p_W = o_W[:, :, None] + l_s[..., None] * d_W[:, :, None]
    return RayBatch(
        field_ids=ids,
        field_valid=field_valid,
        ray_valid=hit & field_valid[:, None],
        near=near,
        far=far,
        l_obs=l_obs,
        z_per_l=1.0 / norm,
        rgb=rgb.view(n_fields, n_rays, 3),
        l_s=l_s,
        p_W=p_W.reshape(n_fields, -1, 3),
    )
