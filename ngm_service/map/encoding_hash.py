"""Voxel hash grid encoding (Instant-NGP style), batched over fields, pure PyTorch.

Resolutions grow geometrically from ``hash_min_resolution`` to ``hash_max_resolution`` cells
across the field cube. Coarse levels whose grid fits the table are indexed densely (no
collisions); finer ones use the XOR hash with primes reduced mod T (exact in int32 because T is
a power of two and XOR only mixes equal bit positions).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.transfer import on
from ngm_service.map.config import EncodingConfig
from ngm_service.map.encoding import Encoding

PRIMES = (1, 2654435761, 805459861)


def level_resolutions(cfg: EncodingConfig) -> np.ndarray:
    """``[L]`` integer grid resolutions (cells per field-cube edge)."""
    res = np.geomspace(cfg.hash_min_resolution, cfg.hash_max_resolution, cfg.levels)
    return np.floor(res).astype(np.int64)


class HashGridEncoding(Encoding):
    """Trilinear voxel hash grid with ``L`` levels, ``C`` features, ``T`` entries per level."""

    vertices = 8

    def __init__(self, cfg: EncodingConfig) -> None:
        super().__init__(cfg)
        T = self.table_size
        self._res_np = level_resolutions(cfg)
        self._res = torch.from_numpy(self._res_np.astype(np.float32))
        # The shift moves points by < 1 cell, so a dense level needs (R + 2)^3 entries.
        self._dense = [bool((r + 2) ** 3 <= T) for r in self._res_np]
        self._primes = [p % T for p in PRIMES]
        self._dense_t = torch.tensor(self._dense)
        # Side of the dense grid per level; 0 on hashed levels keeps their (unused) dense
        # index free of int32 overflow.
        self._side = torch.tensor(
            [int(r) + 2 if d else 0 for r, d in zip(self._res_np, self._dense, strict=True)],
            dtype=torch.int32,
        )

    def _constants(self) -> dict[str, Tensor]:
        return {"_res": self._res, "_dense_t": self._dense_t, "_side": self._side}

    def shift_init(self, n: int, generator: torch.Generator) -> Tensor:
        # Sub-cell shift per level (in cells), so that fields do not share cell boundaries.
        return torch.rand(n, self.levels, 3, generator=generator)

    def vertex_lists(
        self, u: Tensor, shift: Tensor, base: Tensor | None = None
    ) -> tuple[list[Tensor], list[Tensor]]:
        B = u.shape[0]
        dev = u.device
        res = on(self._res, dev)[None, :, None, None]  # [1, L, 1, 1]
        x = u.transpose(1, 2)[:, None] * res + self._shift_per_point(shift)  # [B, L, 3, N]
        x0 = torch.floor(x)
        frac = x - x0
        cell = x0.to(torch.int32)
        mask = self.table_size - 1
        dense = on(self._dense_t, dev)[None, :, None]  # [1, L, 1]
        side = on(self._side, dev)[None, :, None]
        off = self._level_offsets(B, dev, base)  # [B, L, 1 or N]
        idx_c, w_c = [], []
        for corner in range(8):
            bits = [(corner >> i) & 1 for i in range(3)]
            ci = [cell[:, :, i] + bits[i] for i in range(3)]
            wi = [frac[:, :, i] if bits[i] else 1 - frac[:, :, i] for i in range(3)]
            h_dense = torch.remainder(ci[0] + side * (ci[1] + side * ci[2]), self.table_size)
            h = (ci[0] & mask) * self._primes[0]
            h = h ^ (((ci[1] & mask) * self._primes[1]) & mask)
            h = (h ^ (((ci[2] & mask) * self._primes[2]) & mask)) & mask
            idx_c.append(torch.where(dense, h_dense, h) + off)
            w_c.append(wi[0] * wi[1] * wi[2])
        return idx_c, w_c


def reference_hashgrid(
    u: np.ndarray, shift: np.ndarray, cfg: EncodingConfig, table: np.ndarray
) -> np.ndarray:
    """Per-point transcription (slow; for tests): ``[N, L*C]`` features of one field.

    Args:
        u: ``[N, 3]`` unit-cube coordinates.
        shift: ``[L, 3]`` sub-cell shifts.
        cfg: Encoding settings.
        table: ``[L, T, C]``.
    """
    T = 2**cfg.log2_table_size
    res = level_resolutions(cfg)
    C = cfg.features_per_level
    out = np.zeros((u.shape[0], cfg.levels * C))
    for n in range(u.shape[0]):
        for lvl in range(cfg.levels):
            x = np.float32(u[n]) * np.float32(res[lvl]) + np.float32(shift[lvl])
            x0 = np.floor(x)
            fr = x - x0
            for corner in range(8):
                bits = [(corner >> i) & 1 for i in range(3)]
                ci = [int(x0[i]) + bits[i] for i in range(3)]
                w = 1.0
                for i in range(3):
                    w *= fr[i] if bits[i] else 1 - fr[i]
                side = int(res[lvl]) + 2
                if side**3 <= T:
                    h = (ci[0] + side * (ci[1] + side * ci[2])) % T
                else:
                    h = 0
                    for i in range(3):
                        h ^= (ci[i] * PRIMES[i]) % 2**32
                    h %= T
                out[n, lvl * C : (lvl + 1) * C] += w * table[lvl, h]
    return out
