"""Rays, sphere clipping and the stratified samplers (paper supp. "Points")."""

from __future__ import annotations

import torch
from torch import Tensor


def sphere_segments(
    o_W: Tensor, d_W: Tensor, c_W: Tensor, radius_m: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Clip rays to a sphere.

    Args:
        o_W: ``[..., 3]`` ray origins.
        d_W: ``[..., 3]`` unit directions.
        c_W: ``[..., 3]`` sphere centres (broadcastable).
        radius_m: Sphere radius.

    Returns:
        ``(near, far, hit)``: ray distances of the chord, clipped to ``>= 0`` (a camera inside
        the sphere starts at 0), and whether the ray meets the sphere in front of the origin.
    """
    oc = c_W - o_W
    l_c = (oc * d_W).sum(-1)  # distance to the closest approach to the centre
    dist2 = (oc * oc).sum(-1) - l_c * l_c
    half = torch.sqrt((radius_m * radius_m - dist2).clamp_min(0))
    near = (l_c - half).clamp_min(0)
    far = (l_c + half).clamp_min(0)
    hit = (dist2 < radius_m * radius_m) & (far > near)
    return near, far, hit


def stratified(near: Tensor, far: Tensor, n: int, generator: torch.Generator | None) -> Tensor:
    """``n`` stratified samples in ``[near, far]``: one uniform draw per equal bin ``[..., n]``."""
    bins = torch.arange(n, device=near.device, dtype=near.dtype)
    jitter = torch.rand((*near.shape, n), generator=generator, device=near.device)
    t = (bins + jitter) / n
    return near[..., None] + (far - near)[..., None] * t


def training_samples(
    near: Tensor,
    far: Tensor,
    l_obs: Tensor,
    n_uniform: int,
    n_depth: int,
    truncation_m: float,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Uniform + depth-guided sample distances along each ray, sorted.

    ``n_uniform`` stratified samples cover ``[near, far]``; ``n_depth`` cover
    ``[l_obs - tau, l_obs + tau]``, or ``[near, far]`` when the depth is missing (``l_obs <= 0``)
    or outside the segment.

    Returns:
        ``[..., n_uniform + n_depth]`` ray distances.
    """
    parts = [stratified(near, far, n_uniform, generator)]
    if n_depth > 0:
        inside = (l_obs > 0) & (l_obs > near) & (l_obs < far)
        lo = torch.where(inside, l_obs - truncation_m, near)
        hi = torch.where(inside, l_obs + truncation_m, far)
        parts.append(stratified(lo, hi, n_depth, generator))
    return torch.sort(torch.cat(parts, dim=-1), dim=-1).values
