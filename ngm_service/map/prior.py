"""Explicit TSDF prior of every field: a dense grid in the field's own frame.

Each slot holds ``n^3`` grid points spanning the field's cube ``[-r, r]^3`` (``n = ceil(2 r /
voxel) + 1``), flat in x-major order: the truncated SDF ``s = SDF / tau`` in [-1, 1] as int16
(``UNOBSERVED`` where never observed), its observation count (uint8, 0 = never observed), and
optionally a colour with its own count
(colour is fused near the surface only). Fusion (``map.prior_fusion``) writes them; evaluation
interpolates trilinearly over the corners that were observed, and reports the *coverage* (the
interpolation weight of those corners, in [0, 1]): blending weighs each field by it, so a field
that has not seen a point does not vote there.

Why dense per field: fields overlap (a point lies in ~3 balls) and move rigidly with their
anchors, so a per-field grid moves with the field at no cost; ~2 MB a field at the defaults.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.errors import IncompatibleState
from ngm_service.core.growth import grown
from ngm_service.core.transfer import on
from ngm_service.map import cpu_kernels
from ngm_service.map.config import PriorConfig

TSDF_SCALE = 32767.0
"""int16 units per unit of s (s = SDF / tau in [-1, 1])."""
UNOBSERVED = -32768
"""The tsdf of a grid point never observed (weight 0): a read tests one array, not two
(the corners of a trilinear read share half as many cache lines; the weight is for fusion)."""
NO_DATA_S = 1.0
"""Prior s where no corner was observed (free space, as outside every field)."""
NO_DATA_RGB = 0.5
"""Prior colour where no corner has colour."""
FUSION_BLOCK = 8
"""Grid points per edge of the blocks the fusion kernel culls as a whole and reports changes
of (``map.numba_prior``, ``prior_fusion.changed_world_boxes``)."""
KERNEL_ON = frozenset({"cpu"})
"""Device types whose reads without autograd go to the numba kernel once it is compiled
(``cpu_kernels.prior_sample``); the host-sync tests count the torch path of the others."""


def grid_points(radius_m: float, voxel_size_m: float) -> int:
    """Grid points per axis so that the spacing is at most ``voxel_size_m``."""
    return math.ceil(2.0 * radius_m / voxel_size_m - 1e-9) + 1


class FieldPrior:
    """Per-slot TSDF grids of a field bank (grown, cleared and saved with it).

    Args:
        cfg: Prior settings.
        radius_m: Field radius r (the grid spans ``[-r, r]^3`` in the field frame).
        device: Device of the grids.

    Attributes:
        n: Grid points per axis; spacing_m: their spacing.
        tsdf: int16 ``[C, n^3]``; weight: uint8 ``[C, n^3]``.
        rgb: uint8 ``[C, n^3, 3]`` and color_weight uint8 ``[C, n^3]`` (empty without colour).
        contributors: slot -> {keyframe id -> float64 ``T_F_C`` of that keyframe's camera in
            the field frame when it was fused}: a graph update that changes ``T_F_C`` makes the
            fused data stale (``map.prior_upkeep``).
    """

    def __init__(self, cfg: PriorConfig, radius_m: float, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.radius_m = float(radius_m)
        self.device = torch.device(device)
        self.n = grid_points(self.radius_m, cfg.voxel_size_m)
        self.spacing_m = 2.0 * self.radius_m / (self.n - 1)
        self.color = bool(cfg.color)
        self.capacity = 0
        v, cv = self.n**3, self.n**3 if self.color else 0
        self.tsdf = torch.zeros(0, v, dtype=torch.int16, device=self.device)
        self.weight = torch.zeros(0, v, dtype=torch.uint8, device=self.device)
        self.rgb = torch.zeros(0, cv, 3, dtype=torch.uint8, device=self.device)
        self.color_weight = torch.zeros(0, cv, dtype=torch.uint8, device=self.device)
        self.contributors: dict[int, dict[int, np.ndarray]] = {}
        n = self.n
        d = torch.tensor([[a, b, c] for a in (0, 1) for b in (0, 1) for c in (0, 1)])
        self._corner = d.to(self.device)  # [8, 3]
        self._corner_offset = (d[:, 0] * n * n + d[:, 1] * n + d[:, 2]).to(self.device)

    # ------------------------------------------------------------------ slots
    def grow(self, capacity: int) -> None:
        """Reallocate to ``capacity`` slots (new slots unobserved)."""
        extra = capacity - self.capacity
        if extra <= 0:
            return

        def pad(t: Tensor) -> Tensor:
            return grown(t, capacity)

        # one at a time: each old tensor is released before the next one grows
        self.tsdf = grown(self.tsdf, capacity, UNOBSERVED)
        self.weight = pad(self.weight)
        self.rgb = pad(self.rgb)
        self.color_weight = pad(self.color_weight)
        self.capacity = capacity

    def clear(self, ids: Tensor) -> None:
        """Forget everything fused into slots ``ids`` (a new field there)."""
        ids = ids.to(self.device)
        self.tsdf[ids] = UNOBSERVED
        self.weight[ids] = 0
        if self.color:
            self.rgb[ids] = 0
            self.color_weight[ids] = 0
        for i in ids.tolist():
            self.contributors.pop(int(i), None)

    def mark_unobserved(self) -> None:
        """Set the tsdf of every grid point of weight 0 to ``UNOBSERVED`` (after writing the
        grids directly, as tests and benchmarks do; fusion keeps it so by itself)."""
        self.tsdf[self.weight == 0] = UNOBSERVED

    def note_contributor(self, slot: int, keyframe_id: int, T_F_C: np.ndarray) -> None:
        """Record that keyframe ``keyframe_id``, at ``T_F_C`` from the field, was fused into
        ``slot``."""
        self.contributors.setdefault(int(slot), {})[int(keyframe_id)] = np.asarray(
            T_F_C, np.float64
        ).copy()

    def forget_keyframe(self, keyframe_id: int) -> list[int]:
        """Drop a removed keyframe from every slot's contributors; returns those slots (their
        grids still hold its data until they are fused again)."""
        hit = [s for s, kfs in self.contributors.items() if int(keyframe_id) in kfs]
        for s in hit:
            del self.contributors[s][int(keyframe_id)]
        return hit

    # ------------------------------------------------------------- evaluation
    def sample(
        self, field: Tensor, u: Tensor, with_color: bool = True, valid: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Prior at points given in each field's unit cube (``u = p_F / (2 r) + 1/2``).

        The grids are constants of a step or a query: without a gradient in ``u``, on CPU,
        the numba kernel reads them in one pass (``cpu_kernels.prior_sample``; the trilinear
        weights once for SDF and colour, no temporaries); otherwise torch ops do
        (:meth:`sample_torch`, differentiable in ``u``).

        Args:
            field: int64 ``[P]`` slot of each point.
            u: ``[P, 3]`` unit-cube coordinates (differentiable).
            with_color: False leaves the colour at ``NO_DATA_RGB`` (callers that read only
                the coverage or the SDF).
            valid: bool ``[P]``, the pairs to read; the others have no data (coverage 0).

        Returns:
            ``s [P]`` (``NO_DATA_S`` where uncovered), ``rgb [P, 3]`` in [0, 1]
            (``NO_DATA_RGB`` where no colour) and ``coverage [P]`` in [0, 1].
        """
        if self.device.type in KERNEL_ON and not u.requires_grad and u.dtype == torch.float32:
            done = cpu_kernels.prior_sample(self, field, u, with_color, valid)
            if done is not None:
                return done
        s, rgb, cov = self.sample_torch(field, u, with_color)
        if valid is None:
            return s, rgb, cov
        v = on(valid, s.device)
        return (
            torch.where(v, s, NO_DATA_S),
            torch.where(v[:, None], rgb, NO_DATA_RGB),
            torch.where(v, cov, 0.0),
        )

    def sample_torch(
        self, field: Tensor, u: Tensor, with_color: bool = True
    ) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`sample` as torch ops (any device; differentiable in ``u``)."""
        n = self.n
        g = u * float(n - 1)
        inside = ((g >= 0) & (g <= n - 1)).all(dim=-1)
        i0 = g.detach().floor().clamp(0, n - 2).long()
        frac = g - i0.to(g.dtype)  # [P, 3]
        base = ((field.long() * n + i0[:, 0]) * n + i0[:, 1]) * n + i0[:, 2]
        idx = base[:, None] + self._corner_offset[None, :]  # [P, 8]
        c = self._corner.to(g.dtype)
        tri = (c * frac[:, None, :] + (1 - c) * (1 - frac[:, None, :])).prod(dim=-1)  # [P, 8]
        seen = (self.weight.view(-1)[idx] > 0) & inside[:, None]
        a = tri * seen.to(tri.dtype)
        coverage = a.sum(dim=1)
        t = self.tsdf.view(-1)[idx].to(g.dtype) * (1.0 / TSDF_SCALE)
        s = (a * t).sum(dim=1) / coverage.clamp_min(1e-12)
        s = torch.where(coverage > 0, s, torch.full_like(s, NO_DATA_S))
        if not (self.color and with_color):
            rgb = torch.full((field.shape[0], 3), NO_DATA_RGB, dtype=g.dtype, device=g.device)
            return s, rgb, coverage
        ac = tri * ((self.color_weight.view(-1)[idx] > 0) & inside[:, None]).to(tri.dtype)
        cc = ac.sum(dim=1)
        col = self.rgb.view(-1, 3)[idx].to(g.dtype) * (1.0 / 255.0)  # [P, 8, 3]
        rgb = (ac[..., None] * col).sum(dim=1) / cc.clamp_min(1e-12)[:, None]
        rgb = torch.where(cc[:, None] > 0, rgb, torch.full_like(rgb, NO_DATA_RGB))
        return s, rgb, coverage

    # ------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Grids (on CPU) and contributors."""
        return {
            "n": self.n,
            "color": self.color,
            "tsdf": self.tsdf.cpu(),
            "weight": self.weight.cpu(),
            "rgb": self.rgb.cpu(),
            "color_weight": self.color_weight.cpu(),
            "contributors": {
                int(s): {
                    "ids": torch.tensor(sorted(k), dtype=torch.long),
                    "T_F_C": torch.from_numpy(np.stack([k[i] for i in sorted(k)]))
                    if k
                    else torch.zeros(0, 4, 4, dtype=torch.float64),
                }
                for s, k in self.contributors.items()
            },
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (same grid size and colour setting).

        Raises:
            IncompatibleState: The stored grids have another size or colour setting.
        """
        if int(d["n"]) != self.n or bool(d["color"]) != self.color:
            raise IncompatibleState(
                f"stored map has prior grids of {int(d['n'])} points per axis (colour "
                f"{bool(d['color'])}), the settings give {self.n} (colour {self.color}); "
                "map.prior.voxel_size_m and map.prior.color must match the settings it was "
                "written with (or use another data dir)"
            )
        dev = self.device
        self.tsdf = d["tsdf"].to(dev).clone()
        self.weight = d["weight"].to(dev).clone()
        self.mark_unobserved()  # a checkpoint of before UNOBSERVED holds 0 there
        self.rgb = d["rgb"].to(dev).clone()
        self.color_weight = d["color_weight"].to(dev).clone()
        self.capacity = int(self.tsdf.shape[0])
        self.contributors = {
            int(s): {
                int(k): T.numpy().copy() for k, T in zip(v["ids"].tolist(), v["T_F_C"], strict=True)
            }
            for s, v in d["contributors"].items()
        }

    def memory_bytes(self) -> int:
        """Allocated bytes of the grids."""
        return sum(
            t.numel() * t.element_size()
            for t in (self.tsdf, self.weight, self.rgb, self.color_weight)
        )
