"""View rendering: RGB, z-depth and normals of the blended map for a camera pose.

Per ray: a coarse search for the first + to - crossing of the blended s at steps of
``cfg.render_coarse_step_tau * tau`` (only inside [first sphere entry, last sphere exit] of the
field spheres: empty-space skipping), then ``cfg.render_depth_samples`` stratified samples in
[l_hit - tau, l_hit + tau], i.e. the depth-guided density 2 tau / N_dp of training, composited
with the training rule o = 4 sigmoid(eta s) sigmoid(-eta s), w_i = o_i prod_{j<i} (1 - o_j).
Away from the surface s ~ +1 and o ~ 1e-8, so skipping those samples does not change the result.
The weights and compositing are the training ones (``rendering.volume``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from ngm_service.core.types import Intrinsics, RenderResult
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.blend import blend
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.sdf import sdf_gradient, to_uint8
from ngm_service.rendering.volume import composite, render_weights

_MIN_ACCUMULATION = 0.5


def render_view(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    T_W_C: np.ndarray,
    intrinsics: Intrinsics,
    *,
    geometry_factor: float = 20.0,
    with_normals: bool = False,
) -> RenderResult:
    """Render the map seen from a camera.

    Args:
        bank: The field bank.
        index: Index of the fields to blend.
        cfg: Query settings (far plane, steps, chunking).
        T_W_C: [4, 4] camera-to-world pose (OpenCV camera).
        intrinsics: Pinhole camera; the image has its width x height.
        geometry_factor: eta of the occupancy (the map's setting).
        with_normals: Also return unit world normals (SDF gradient) at the rendered depth.

    Returns:
        uint8 RGB (black where nothing is hit), float32 z-depth (0 where nothing is hit) and
        optional normals.
    """
    h, w = intrinsics.height, intrinsics.width
    v, u = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    d_C = np.stack(
        [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones_like(u)],
        -1,
    ).reshape(-1, 3)
    T = np.asarray(T_W_C, np.float64)
    dir_W = d_C @ T[:3, :3].T
    norm = np.linalg.norm(dir_W, axis=1, keepdims=True)
    rays = torch.from_numpy(np.concatenate([dir_W / norm, 1.0 / norm], 1).astype(np.float32))
    origin = torch.from_numpy(T[:3, 3].astype(np.float32))
    rgb, depth, normals = [], [], []
    for start in range(0, rays.shape[0], cfg.render_chunk_rays):
        chunk = rays[start : start + cfg.render_chunk_rays].to(bank.device)
        c, z, n = _render_rays(
            bank, index, cfg, origin.to(bank.device), chunk, geometry_factor, with_normals
        )
        rgb.append(c)
        depth.append(z)
        normals.append(n)
    return RenderResult(
        rgb=to_uint8(torch.cat(rgb)).reshape(h, w, 3),
        depth_m=torch.cat(depth).cpu().numpy().reshape(h, w).astype(np.float32),
        normals_W=torch.cat(normals).cpu().numpy().reshape(h, w, 3).astype(np.float32)
        if with_normals
        else None,
    )


def sphere_span(
    origin: torch.Tensor, dirs: torch.Tensor, centers_W: torch.Tensor, radius_m: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """[first entry, last exit] of rays over all field spheres (+inf, -inf when none is hit)."""
    if centers_W.shape[0] == 0:
        n = dirs.shape[0]
        return dirs.new_full((n,), math.inf), dirs.new_full((n,), -math.inf)
    oc = centers_W[None, :, :] - origin[None, None, :]
    b = (oc * dirs[:, None, :]).sum(-1)
    disc = b**2 - (oc**2).sum(-1) + radius_m**2
    hit = disc > 0
    root = torch.sqrt(disc.clamp_min(0.0))
    enter = torch.where(hit, b - root, torch.full_like(b, math.inf)).min(1).values
    leave = torch.where(hit, b + root, torch.full_like(b, -math.inf)).max(1).values
    return enter.clamp_min(0.0), leave


def _render_rays(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    origin: torch.Tensor,
    rays: torch.Tensor,
    eta: float,
    with_normals: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Colour [R, 3], z-depth [R] and normals [R, 3] of a chunk of rays (unit dir, z per metre)."""
    tau = float(bank.truncation_m)
    dirs, z_per_m = rays[:, :3], rays[:, 3]
    n_rays = rays.shape[0]
    centers = torch.as_tensor(index.centers_W, dtype=torch.float32, device=rays.device)
    enter, leave = sphere_span(origin, dirs, centers, float(bank.radius_m))
    leave = leave.clamp_max(cfg.render_far_m)
    step = cfg.render_coarse_step_tau * tau
    hit_l = torch.full((n_rays,), math.nan, device=rays.device)
    live = torch.nonzero(leave > enter).reshape(-1)
    if live.numel():
        n_steps = math.ceil(float((leave[live] - enter[live]).max()) / step) + 1
        ls = enter[live, None] + step * torch.arange(n_steps, device=rays.device)[None, :]
        valid = ls <= leave[live, None]
        pts = origin + ls[..., None] * dirs[live, None, :]
        s = torch.ones_like(ls)
        s[valid] = blend(bank, index, pts[valid], cfg).s
        cross = (s[:, :-1] > 0) & (s[:, 1:] <= 0)
        has = cross.any(1)
        k = torch.argmax(cross.to(torch.uint8), dim=1)
        rows = torch.arange(live.numel(), device=rays.device)
        s0, s1 = s[rows, k], s[rows, k + 1]
        frac = s0 / (s0 - s1).clamp_min(1e-6)
        hit_l[live[has]] = (ls[rows, k] + frac * step)[has]
    return _composite(bank, index, cfg, origin, dirs, z_per_m, hit_l, eta, with_normals)


def _composite(
    bank: Any,
    index: FieldIndex,
    cfg: QueryConfig,
    origin: torch.Tensor,
    dirs: torch.Tensor,
    z_per_m: torch.Tensor,
    hit_l: torch.Tensor,
    eta: float,
    with_normals: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Volume rendering of the depth-guided window around each ray's first crossing."""
    tau = float(bank.truncation_m)
    n_rays = dirs.shape[0]
    rgb = torch.zeros((n_rays, 3), device=dirs.device)
    depth = torch.zeros(n_rays, device=dirs.device)
    normals = torch.zeros((n_rays, 3), device=dirs.device)
    hit = torch.nonzero(torch.isfinite(hit_l)).reshape(-1)
    if hit.numel() == 0:
        return rgb, depth, normals
    n = cfg.render_depth_samples
    offs = (torch.arange(n, device=dirs.device) + 0.5) / n * 2.0 * tau - tau
    ls = (hit_l[hit, None] + offs[None, :]).clamp_min(0.0)
    pts = origin + ls[..., None] * dirs[hit, None, :]
    out = blend(bank, index, pts.reshape(-1, 3), cfg, with_color=True)
    weight, acc = render_weights(out.s.reshape(-1, n), eta)
    colour = composite(weight, out.rgb.reshape(-1, n, 3))
    ok = acc >= _MIN_ACCUMULATION
    exp_l = (weight * ls).sum(1) / acc.clamp_min(1e-6)
    rgb[hit] = colour
    depth[hit] = torch.where(ok, exp_l * z_per_m[hit], torch.zeros_like(exp_l))
    if with_normals:
        p_hit = origin + exp_l[:, None] * dirs[hit]
        g = sdf_gradient(bank, index, p_hit, cfg)
        unit = g / g.norm(dim=1, keepdim=True).clamp_min(1e-9)
        normals[hit] = torch.where(ok[:, None], unit, torch.zeros_like(unit))
    return rgb, depth, normals
