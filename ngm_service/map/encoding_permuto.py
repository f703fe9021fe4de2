"""Permutohedral lattice hash encoding (PermutoSDF, as used by the paper), pure PyTorch.

Algorithm per point and level: reference digest §5.2 (d = 3, 4 simplex vertices). Vectorised
over ``[B, L, N]``: the rank comes from the 6 pairwise comparisons, the barycentric weights
from the residuals put into rank order (selects, which inductor fuses), and the hash
``((k0 P + k1) P + k2) P mod T`` is evaluated as ``k0 P^3 + k1 P^2 + k2 P`` with every factor
reduced mod T first, which keeps int32 arithmetic exact (T is a power of two).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.transfer import on
from ngm_service.map.config import EncodingConfig
from ngm_service.map.encoding import Encoding

HASH_PRIME = 2531011
SHIFT_STD = 10.0  # std of the random per-level lattice shift (unit-cube units), as PermutoSDF


def level_scales(cfg: EncodingConfig) -> np.ndarray:
    """``[L]`` lattice scales sigma_l, geometric from coarsest to finest."""
    return np.geomspace(cfg.coarsest_scale, cfg.finest_scale, cfg.levels)


def scale_factors(cfg: EncodingConfig) -> np.ndarray:
    """``[L, 3]`` float32 multipliers ``1 / (sigma_l sqrt((i+1)(i+2)))``."""
    sig = level_scales(cfg)[:, None]
    i = np.arange(3)[None, :]
    return (1.0 / (sig * np.sqrt((i + 1) * (i + 2)))).astype(np.float32)


class PermutohedralEncoding(Encoding):
    """Permutohedral lattice with ``L`` levels, ``C`` features and ``T`` entries per level."""

    vertices = 4

    def __init__(self, cfg: EncodingConfig) -> None:
        super().__init__(cfg)
        self._sf = torch.from_numpy(scale_factors(cfg))  # [L, 3]
        T = self.table_size
        self._primes = [pow(HASH_PRIME, 3 - i, 2**32) % T for i in range(3)]  # k0, k1, k2

    def _constants(self) -> dict[str, Tensor]:
        return {"_sf": self._sf}

    def shift_init(self, n: int, generator: torch.Generator) -> Tensor:
        return torch.randn(n, self.levels, 3, generator=generator) * SHIFT_STD

    def vertex_lists(
        self, u: Tensor, shift: Tensor, base: Tensor | None = None
    ) -> tuple[list[Tensor], list[Tensor]]:
        B = u.shape[0]
        sf = on(self._sf, u.device)
        u_t = u.transpose(1, 2)  # [B, 3, N]
        sh = self._shift_per_point(shift)  # [B, L, 3, 1 or N]
        c = [(u_t[:, None, i, :] + sh[:, :, i]) * sf[None, :, i, None] for i in range(3)]
        # Every quantity is a list of [B, L, N] tensors (one per lattice coordinate), never a
        # stacked [B, L, 4, N] one: inductor fuses the lists into far fewer passes over memory
        # (compiled 50 -> 33 ms per 98k-point batch; it still keeps some [B, L, N]
        # intermediates in buffers). Elevation onto the hyperplane in the reference's
        # accumulation order.
        s21 = c[2] + c[1]
        e = [s21 + c[0], s21 - c[0], c[2] - 2 * c[1], -3 * c[2]]
        rem0 = [self._nearest_rem0(x) for x in e]
        sum_r = ((rem0[0] + rem0[1] + rem0[2] + rem0[3]) * 0.25).round().to(torch.int32)
        rank = self._rank([x - r for x, r in zip(e, rem0, strict=True)])
        for i in range(4):
            r = rank[i] + sum_r
            over, under = (r > 3).to(torch.int32), (r < 0).to(torch.int32)
            rank[i] = r - 4 * over + 4 * under
            rem0[i] = rem0[i] - 4 * over.to(rem0[i].dtype) + 4 * under.to(rem0[i].dtype)
        delta = [(x - r) * 0.25 for x, r in zip(e, rem0, strict=True)]
        # Residuals in rank order, D_j = delta_i of the coordinate with rank 3 - j, then
        # b_j = D_j - D_{j-1}. Selects instead of a scatter: inductor fuses them (2x faster).
        D = [sum(torch.where(rank[i] == 3 - j, delta[i], 0.0) for i in range(4)) for j in range(4)]
        w = [1.0 + D[0] - D[3], D[1] - D[0], D[2] - D[1], D[3] - D[2]]
        off = self._level_offsets(B, u.device, base)  # [B, L, 1 or N], folded into each vertex
        rem0_i = [r.to(torch.int32) for r in rem0[:3]]
        return self._hash(rem0_i, rank[:3], off), w

    @staticmethod
    def _nearest_rem0(e: Tensor) -> Tensor:
        """Each elevated coordinate rounded to the nearer multiple of 4 (ties go down)."""
        v = e * 0.25
        up = torch.ceil(v) * 4
        down = torch.floor(v) * 4
        return torch.where(up - e < e - down, up, down)

    @staticmethod
    def _rank(res: list[Tensor]) -> list[Tensor]:
        """Rank of each of the 4 residuals (number of smaller ones; ties by position)."""
        r = [torch.zeros_like(res[0], dtype=torch.int32) for _ in range(4)]
        for i in range(3):
            for j in range(i + 1, 4):
                lt = (res[i] < res[j]).to(torch.int32)
                r[i] = r[i] + lt
                r[j] = r[j] + (1 - lt)
        return r

    def _hash(self, rem0: list[Tensor], rank: list[Tensor], offset: Tensor) -> list[Tensor]:
        """4 ``[B, L, N]`` int32 rows (hash + table ``offset``) of the simplex vertices."""
        mask = self.table_size - 1
        verts = []
        for vtx in range(4):
            h = None
            for i in range(3):
                key = rem0[i] + vtx - 4 * (rank[i] > 3 - vtx).to(torch.int32)
                term = (key & mask) * self._primes[i]
                h = term if h is None else h + term
            verts.append((h & mask) + offset)
        return verts


def reference_permutohedral(
    u: np.ndarray, shift: np.ndarray, cfg: EncodingConfig, table: np.ndarray
) -> np.ndarray:
    """Per-point transcription of digest §5.2 (slow; for tests). Returns ``[N, L*C]``.

    Args:
        u: ``[N, 3]`` unit-cube coordinates.
        shift: ``[L, 3]`` lattice shifts.
        cfg: Encoding settings.
        table: ``[L, T, C]`` one field's table.
    """
    sf = scale_factors(cfg)
    T = 2**cfg.log2_table_size
    d = 3
    f32 = np.float32
    out = np.zeros((u.shape[0], cfg.levels * cfg.features_per_level), np.float64)
    for n in range(u.shape[0]):
        for lvl in range(cfg.levels):
            cf = [f32(f32(u[n, i]) + f32(shift[lvl, i])) * sf[lvl, i] for i in range(3)]
            elevated = [f32(0)] * (d + 1)
            sm = f32(0)
            for i in range(d, 0, -1):
                elevated[i] = f32(sm - f32(i) * cf[i - 1])
                sm = f32(sm + cf[i - 1])
            elevated[0] = sm
            rem0 = [0] * (d + 1)
            total = 0
            for i in range(d + 1):
                up = math.ceil(float(f32(elevated[i] * f32(0.25)))) * 4
                down = math.floor(float(f32(elevated[i] * f32(0.25)))) * 4
                rem0[i] = up if f32(up) - elevated[i] < elevated[i] - f32(down) else down
                total += rem0[i]
            total //= d + 1
            rank = [0] * (d + 1)
            for i in range(d):
                for j in range(i + 1, d + 1):
                    if elevated[i] - f32(rem0[i]) < elevated[j] - f32(rem0[j]):
                        rank[i] += 1
                    else:
                        rank[j] += 1
            for i in range(d + 1):
                rank[i] += total
                if rank[i] > d:
                    rank[i] -= d + 1
                    rem0[i] -= d + 1
                elif rank[i] < 0:
                    rank[i] += d + 1
                    rem0[i] += d + 1
            bary = [0.0] * (d + 2)
            for i in range(d + 1):
                delta = float(elevated[i] - f32(rem0[i])) / (d + 1)
                bary[d - rank[i]] += delta
                bary[d + 1 - rank[i]] -= delta
            bary[0] += 1.0 + bary[d + 1]
            for rmd in range(d + 1):
                k = 0
                for i in range(d):
                    key = rem0[i] + rmd - (d + 1 if rank[i] > d - rmd else 0)
                    k = ((k + key) * HASH_PRIME) % 2**32
                h = k % T
                c0 = lvl * cfg.features_per_level
                out[n, c0 : c0 + cfg.features_per_level] += bary[rmd] * table[lvl, h]
    return out
