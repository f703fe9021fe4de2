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

from ngm_service.core.geometry import pixel_rays_C, sphere_visibility
from ngm_service.rendering.rays import sphere_segments, training_samples
from ngm_service.training.keyframe_tables import KeyframeTables


@dataclass
class RayBatch:
    """Rays and sample points of one step; ``B`` fields x ``R`` rays x ``S`` samples.

    Attributes:
        field_ids: ``[B]`` field slots.
        field_valid: ``[B]`` row is a live field seen by at least one keyframe (the others
            are trained on nothing and written back unchanged).
        ray_valid: ``[B, R]`` ray meets the field's sphere (and the row is valid).
        near, far: ``[B, R]`` chord of the ray through the sphere (ray distance, metres).
        l_obs: ``[B, R]`` observed ray distance to the surface (0 = missing).
        z_per_l: ``[B, R]`` z-depth per unit of ray distance.
        rgb: ``[B, R, 3]`` observed colour in [0, 1].
        l_s: ``[B, R, S]`` sample ray distances, sorted.
        p_W: ``[B, R * S, 3]`` sample points.
        distinct: Every row holds another field (False only for a bank with fewer slots
            than rows: then the invalid rows repeat a valid one's slot).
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
    distinct: bool = True


@dataclass(frozen=True)
class FieldDraw:
    """Candidate fields of a step, a fixed number of distinct slots.

    Attributes:
        slots: ``[M]`` distinct bank slots; the first ``n_observed`` were drawn from the
            observed fields.
        valid: ``[M]`` bool, the slot holds a live field of its group (the others fill the
            fixed shape: a group with fewer live fields than wanted).
        n_observed: Candidates drawn from the observed fields.
        k_observed: Observed fields a step wants (of ``n_fields``).
    """

    slots: Tensor
    valid: Tensor
    n_observed: int
    k_observed: int


def sample_fields(
    alive: Tensor,
    observed: Tensor | None,
    n_observed: int,
    n_fields: int,
    observed_fraction: float,
    generator: torch.Generator,
    oversample: int = 1,
) -> FieldDraw:
    """Candidate fields in preference order: observed ones first, then the others.

    Fixed shapes only (no host round trip on CUDA): a random key per slot, the best keys of
    each group by ``topk``; slots of the wrong group or dead fill the shape, marked invalid.

    Args:
        alive: ``[C]`` bool live slots of the bank.
        observed: ``[C]`` bool slots seen in the current frame (or None).
        n_observed: Live observed slots (known on the host when the frame came in).
        n_fields: N_f.
        observed_fraction: Share of N_f drawn from the observed fields.
        generator: Random source (on the bank's device).
        oversample: Candidates per wanted field, so that fields no keyframe sees can be
            replaced (:func:`choose_fields`).
    """
    C = alive.shape[0]
    m = min(n_fields * oversample, C)
    k_obs = min(round(n_fields * observed_fraction), n_observed) if observed is not None else 0
    n1 = min(k_obs * oversample, m)
    key = torch.rand(C, generator=generator, device=alive.device)
    parts, valid = [], []
    if n1:
        s1 = torch.where(alive & observed, key, -1.0)
        top1 = torch.topk(s1, n1).indices
        parts.append(top1)
        valid.append(s1.index_select(0, top1) >= 0)
    s2 = torch.where(alive, key, -1.0)  # observed ones not drawn above are "others" too
    if n1:
        s2 = s2.index_fill(0, parts[0], -2.0)  # distinct from the observed candidates
    top2 = torch.topk(s2, m - n1).indices
    parts.append(top2)
    valid.append(s2.index_select(0, top2) >= 0)
    return FieldDraw(torch.cat(parts), torch.cat(valid), n1, k_obs)


def choose_fields(draw: FieldDraw, visible: Tensor, n_fields: int) -> tuple[Tensor, Tensor]:
    """``n_fields`` rows of visible candidates: ``k_observed`` observed ones first, then the
    others (not observed before observed), in fixed shapes.

    Returns:
        ``(slots [n_fields], valid [n_fields])`` sorted by slot; rows beyond the visible
        candidates are invalid, and repeat a slot only when the bank has fewer than
        ``n_fields`` slots (:attr:`RayBatch.distinct` is then False).
    """
    M = draw.slots.shape[0]
    vis = visible & draw.valid
    pos = torch.arange(M, device=vis.device)
    is_obs = pos < draw.n_observed
    first = vis & is_obs & (torch.cumsum((vis & is_obs).long(), 0) <= draw.k_observed)
    group = torch.where(first, 0, torch.where(vis & ~is_obs, 1, torch.where(vis, 2, 3)))
    order = torch.argsort(group * M + pos)[: min(n_fields, M)]
    slots, valid = draw.slots[order], group[order] < 3
    if n_fields > M:  # fewer slots than rows: repeat the first, invalid
        extra = n_fields - M
        slots = torch.cat([slots, slots[:1].expand(extra)])
        valid = torch.cat([valid, torch.zeros(extra, dtype=torch.bool, device=vis.device)])
    slots, perm = torch.sort(slots)
    return slots, valid[perm]


def visible_fields(
    centers_W: Tensor,
    tables: KeyframeTables,
    radius_m: float,
    dirs: Tensor,
    depth_range_m: tuple[float, float],
) -> Tensor:
    """``[B]`` bool: at least one keyframe sees the field's sphere (same test as the rays)."""
    vis, *_ = sphere_visibility(
        centers_W,
        radius_m,
        dirs,
        tables.T_W_K,
        tables.intr,
        tables.image_hw,
        _depth_lookup(tables, depth_range_m),
    )
    return vis.any(dim=1)


def _depth_lookup(tables: KeyframeTables, depth_range_m: tuple[float, float]):
    lo, hi = depth_range_m
    return lambda k, v, u: tables.depth_at(k, v, u, lo, hi)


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
    corners = (
        (torch.where(front, u, big).amin(-1), 0.0, W - 1),
        (torch.where(front, v, big).amin(-1), 0.0, H - 1),
        (torch.where(front, u, -big).amax(-1), W - 1, W - 1),
        (torch.where(front, v, -big).amax(-1), H - 1, H - 1),
    )
    # Python scalars only: a constant tensor made here would be an upload per step on CUDA
    return torch.stack(
        [
            torch.floor(torch.where(full, whole, c) + 0.5).clamp(0.0, float(lim))
            for c, whole, lim in corners
        ],
        dim=-1,
    )


def sample_rays(
    field_ids: Tensor,
    row_valid: Tensor,
    centers_W: Tensor,
    tables: KeyframeTables,
    n_rays: int,
    n_uniform: int,
    n_depth: int,
    radius_m: float,
    truncation_m: float,
    depth_range_m: tuple[float, float],
    generator: torch.Generator,
    dirs: Tensor,
    ray_oversample: int = 2,
) -> RayBatch:
    """Rays and points for the ``B`` rows ``field_ids`` (see module doc); ``row_valid``
    marks the rows that are real candidates (:func:`choose_fields`).

    ``ray_oversample`` candidate pixels per ray are drawn from the boxes and the rays that meet
    the sphere are kept first, so few rays are wasted on the corners of a box.
    """
    dev = centers_W.device
    B = field_ids.shape[0]
    T_W_K, intr, hw = tables.T_W_K, tables.intr, tables.image_hw
    depth_lookup = _depth_lookup(tables, depth_range_m)
    vis, u, v, z = sphere_visibility(centers_W, radius_m, dirs, T_W_K, intr, hw, depth_lookup)
    vis = vis & row_valid[:, None]
    field_valid = vis.any(dim=1)
    zc = ((centers_W[:, None] - T_W_K[None, :, :3, 3]) * T_W_K[None, :, :3, 2]).sum(-1)
    boxes = _pixel_boxes(u, v, z, zc, radius_m, hw)  # [B, K, 4]
    probs = torch.where(field_valid[:, None], vis.float(), torch.ones_like(vis, dtype=torch.float))
    n_cand = n_rays * max(1, ray_oversample)
    k_ray = torch.multinomial(probs, n_cand, replacement=True, generator=generator)  # [B, R']
    box = torch.gather(boxes, 1, k_ray[..., None].expand(-1, -1, 4))  # [B, R', 4]
    r = torch.rand(B, n_cand, 2, generator=generator, device=dev)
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
    near, far, hit = sphere_segments(o_W, d_W, centers_W[:, None], radius_m)
    if n_cand > n_rays:  # keep hits first, in random order (the draw is already random)
        keep = torch.topk(hit.float() + 0.5 * r[..., 0], n_rays, dim=1).indices
        k_ray, px, py, norm, near, far, hit = (
            torch.gather(t, 1, keep) for t in (k_ray, px, py, norm, near, far, hit)
        )
        d_W, o_W = (torch.gather(t, 1, keep[..., None].expand(-1, -1, 3)) for t in (d_W, o_W))
    k_flat = k_ray.reshape(-1)
    pxl, pyl = px.long().reshape(-1), py.long().reshape(-1)
    z_obs = depth_lookup(k_flat, pyl, pxl)
    rgb = tables.rgb_at(k_flat, pyl, pxl)
    l_obs = z_obs.view(B, n_rays) * norm
    l_s = training_samples(near, far, l_obs, n_uniform, n_depth, truncation_m, generator)
    p_W = o_W[:, :, None] + l_s[..., None] * d_W[:, :, None]
    return RayBatch(
        field_ids=field_ids,
        field_valid=field_valid,
        ray_valid=hit & field_valid[:, None],
        near=near,
        far=far,
        l_obs=l_obs,
        z_per_l=1.0 / norm,
        rgb=rgb.view(B, n_rays, 3),
        l_s=l_s,
        p_W=p_W.reshape(B, -1, 3),
    )
