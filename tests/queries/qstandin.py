"""Tiny analytic stand-in of the contract's FieldBank (tests only).

Every field returns the truncated SDF of one analytic scene (a sphere or an axis-aligned box
room) in units of tau plus a per-field offset ``bias[i]`` (so blending is observable), and a
colour that is a smooth function of the world position.
"""

from __future__ import annotations

import numpy as np
import torch


class AnalyticBank:
    """Fields at given centres that all see the same analytic SDF (+ per-field bias)."""

    def __init__(
        self,
        centers_W: np.ndarray,
        *,
        radius_m: float = 1.0,
        truncation_m: float = 0.1,
        sphere: tuple[tuple[float, float, float], float] | None = None,
        box: tuple[np.ndarray, np.ndarray] | None = None,
        bias: np.ndarray | None = None,
    ) -> None:
        n = len(centers_W)
        self.radius_m, self.truncation_m = radius_m, truncation_m
        self.device = torch.device("cpu")
        self.capacity = n
        self.alive = torch.ones(n, dtype=torch.bool)
        self.T_W_F = torch.eye(4).repeat(n, 1, 1)
        self.T_W_F[:, :3, 3] = torch.as_tensor(centers_W, dtype=torch.float32)
        self.iterations = torch.full((n,), 100, dtype=torch.long)
        self.parent = torch.zeros(n, dtype=torch.long)
        self.version = 0
        self.bias = torch.zeros(n) if bias is None else torch.as_tensor(bias, dtype=torch.float32)
        self.sphere, self.box = sphere, box
        self.infer_calls = 0

    def alive_ids(self) -> torch.Tensor:
        return torch.nonzero(self.alive).reshape(-1)

    def centers_W(self) -> torch.Tensor:
        return self.T_W_F[:, :3, 3]

    def set_poses(self, ids: torch.Tensor, T_W_F: torch.Tensor) -> None:
        self.T_W_F[ids] = T_W_F
        self.version += 1

    def true_sdf(self, p: torch.Tensor) -> torch.Tensor:
        """Exact (untruncated) SDF of the scene, metres."""
        if self.sphere is not None:
            c, r = self.sphere
            return (p - torch.tensor(c, dtype=p.dtype)).norm(dim=-1) - r
        lo, hi = (torch.as_tensor(v, dtype=p.dtype) for v in self.box)
        # inside the room: distance to the nearest wall (positive = free space)
        return torch.minimum(p - lo, hi - p).min(dim=-1).values

    def forward(self, field_ids: torch.Tensor, p_W: torch.Tensor, params=None) -> torch.Tensor:
        s = (self.true_sdf(p_W) / self.truncation_m).clamp(-1.0, 1.0)
        s = s + self.bias[field_ids][:, None]
        rgb = torch.sigmoid(p_W)
        return torch.cat([rgb, s[..., None]], dim=-1)

    @torch.no_grad()
    def infer(self, field_ids: torch.Tensor, p_W: torch.Tensor) -> torch.Tensor:
        self.infer_calls += 1
        return self.forward(field_ids, p_W)

    @torch.no_grad()
    def infer_pairs(self, field: torch.Tensor, p_W: torch.Tensor) -> torch.Tensor:
        """``[P, 4]`` output of field ``field[i]`` at ``p_W[i]`` (one evaluation per pair)."""
        self.infer_calls += 1
        return self.forward(field, p_W[:, None])[:, 0]


def grid_centers(lo, hi, step) -> np.ndarray:
    """Field centres on a regular grid inside [lo, hi]."""
    axes = [np.arange(a, b + 1e-9, step) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
