"""SE(3) and pinhole helpers in torch (batched; poses are 4x4 ``T_A_B`` mapping B -> A).

Camera convention: OpenCV (x right, y down, z forward); pixel (u, v) has its centre at (u, v).
Intrinsics travel as ``[..., 4]`` tensors ``(fx, fy, cx, cy)``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor


def invert_se3(T_A_B: Tensor) -> Tensor:
    """Inverse of rigid transforms ``[..., 4, 4]`` (uses R^T, never a general inverse)."""
    R = T_A_B[..., :3, :3]
    t = T_A_B[..., :3, 3:]
    R_t = R.transpose(-1, -2)
    out = torch.zeros_like(T_A_B)
    out[..., :3, :3] = R_t
    out[..., :3, 3:] = -R_t @ t
    out[..., 3, 3] = 1
    return out


def invert_se3_np(T_A_B: np.ndarray) -> np.ndarray:
    """Numpy version of :func:`invert_se3` (float64 in, float64 out)."""
    T_A_B = np.asarray(T_A_B, np.float64)
    out = np.zeros_like(T_A_B)
    R_t = np.swapaxes(T_A_B[..., :3, :3], -1, -2)
    out[..., :3, :3] = R_t
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", R_t, T_A_B[..., :3, 3])
    out[..., 3, 3] = 1
    return out


def transform_points(T_A_B: Tensor, p_B: Tensor) -> Tensor:
    """Apply ``T_A_B [..., 4, 4]`` to points ``p_B [..., N, 3]`` (broadcast over leading dims)."""
    R = T_A_B[..., :3, :3]
    t = T_A_B[..., None, :3, 3]
    return p_B @ R.transpose(-1, -2) + t


def project(p_C: Tensor, intr: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Pinhole projection of camera-frame points.

    Args:
        p_C: ``[..., 3]`` points in the camera frame.
        intr: ``[..., 4]`` (fx, fy, cx, cy), broadcastable against ``p_C[..., 0]``.

    Returns:
        ``(u, v, z)``: pixel coordinates and z-depth; u, v are garbage where z <= 0.
    """
    z = p_C[..., 2]
    z_safe = torch.where(z > 1e-9, z, torch.ones_like(z))
    u = intr[..., 0] * p_C[..., 0] / z_safe + intr[..., 2]
    v = intr[..., 1] * p_C[..., 1] / z_safe + intr[..., 3]
    return u, v, z


def pixel_rays_C(u: Tensor, v: Tensor, intr: Tensor) -> Tensor:
    """Camera-frame ray directions with z = 1 through pixel centres ``(u, v)``: ``[..., 3]``."""
    x = (u - intr[..., 2]) / intr[..., 0]
    y = (v - intr[..., 3]) / intr[..., 1]
    return torch.stack([x, y, torch.ones_like(x)], dim=-1)


def backproject_depth(
    depth_m: Tensor,
    intr: Tensor,
    T_W_C: Tensor,
    min_depth_m: float,
    max_depth_m: float,
    stride: int = 1,
) -> Tensor:
    """World points of every valid pixel of one depth image.

    Args:
        depth_m: ``[H, W]`` z-depth, metres (0 = missing).
        intr: ``[4]`` (fx, fy, cx, cy).
        T_W_C: ``[4, 4]`` camera-to-world pose.
        min_depth_m: Depth at or below this is treated as missing.
        max_depth_m: Depth above this is treated as missing.
        stride: Only every ``stride``-th pixel along both axes (rows and columns 0, s, 2s, ...).

    Returns:
        ``[P, 3]`` world points, same dtype as ``T_W_C``.
    """
    sub = depth_m[::stride, ::stride] if stride > 1 else depth_m
    v, u = torch.nonzero((sub > min_depth_m) & (sub <= max_depth_m), as_tuple=True)
    z = sub[v, u].to(T_W_C.dtype)
    v, u = v * stride, u * stride
    d_C = pixel_rays_C(u.to(T_W_C.dtype), v.to(T_W_C.dtype), intr.to(T_W_C.dtype))
    return transform_points(T_W_C, d_C * z[:, None])


def sphere_directions(n: int, generator: torch.Generator | None = None) -> Tensor:
    """``n`` unit vectors uniform on the sphere (normalised Gaussians), float32 ``[n, 3]`` on
    the generator's device (CPU without one)."""
    dev = generator.device if generator is not None else None
    d = torch.randn(n, 3, generator=generator, device=dev)
    return d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)


def sphere_visibility(
    centers_W: Tensor,
    radius_m: float,
    dirs: Tensor,
    T_W_K: Tensor,
    intr_K: Tensor,
    image_hw: tuple[int, int],
    depth_lookup,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Which keyframes see which field sphere (paper supp. "Rays"), all pairs at once.

    A field is visible in a keyframe when at least one point on its sphere lies in front of the
    camera, inside the image and in front of a valid observed depth at its pixel (a per-point AND,
    stricter than the research code's independent "any" masks).

    Args:
        centers_W: ``[B, 3]`` field centres.
        radius_m: Sphere radius.
        dirs: ``[Q, 3]`` unit directions of the sphere points.
        T_W_K: ``[K, 4, 4]`` current keyframe poses.
        intr_K: ``[K, 4]`` keyframe intrinsics.
        image_hw: ``(H, W)`` of the keyframe images.
        depth_lookup: ``f(k [M], v [M], u [M]) -> depth_m [M]`` (0 = missing), long indices.

    Returns:
        ``(visible [B, K] bool, u [B, K, Q], v [B, K, Q], z [B, K, Q])`` of the sphere points.
    """
    H, W = image_hw
    q_W = centers_W[:, None, :] + radius_m * dirs[None, :, :]  # [B, Q, 3]
    T_K_W = invert_se3(T_W_K)  # [K, 4, 4]
    q_K = transform_points(T_K_W[None], q_W[:, None])  # [B, K, Q, 3]
    u, v, z = project(q_K, intr_K[None, :, None, :])
    ui = torch.floor(u + 0.5)
    vi = torch.floor(v + 0.5)
    inside = (z > 0) & (ui >= 0) & (ui < W) & (vi >= 0) & (vi < H)
    B, K, Q = z.shape
    k_idx = torch.arange(K, device=z.device)[None, :, None].expand(B, K, Q)
    ui_l = ui.clamp(0, W - 1).long()
    vi_l = vi.clamp(0, H - 1).long()
    d_obs = depth_lookup(k_idx.reshape(-1), vi_l.reshape(-1), ui_l.reshape(-1)).reshape(B, K, Q)
    seen = inside & (d_obs > 0) & (z < d_obs)
    return seen.any(dim=-1), u, v, z
