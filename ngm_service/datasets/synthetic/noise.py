"""A Kinect-v1-like depth noise model (off by default in synthetic datasets).

* Range: depth outside ``[0.4, 8.0]`` m is missing.
* Axial noise: Gaussian with ``sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2`` metres (Nguyen, Izadi and
  Lovell, 3DIMPVT 2012), spatially correlated over 2x2 pixel blocks.
* Disparity quantisation: depth snapped to the 1/8-pixel disparity grid of a 7.5 cm baseline,
  580 px focal length sensor.
* Dropout: pixels at depth discontinuities (jump > 4 % of depth to a 4-neighbour) are lost with
  probability 0.6, and 0.5 % of all pixels at random.

Deterministic: the generator is seeded with ``(seed, frame_index)``.
"""

from __future__ import annotations

import numpy as np


def kinect_noise(depth_m: np.ndarray, seed: int, frame_index: int) -> np.ndarray:
    """Return a noisy copy of ``depth_m`` (float32 ``[H, W]``, 0 = missing)."""
    rng = np.random.default_rng([int(seed), int(frame_index), 0x4B1])
    z = depth_m.astype(np.float32, copy=True)
    valid = (z >= 0.4) & (z <= 8.0)
    h, w = z.shape
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    coarse = rng.standard_normal(((h + 1) // 2, (w + 1) // 2)).astype(np.float32)
    n = np.repeat(np.repeat(coarse, 2, axis=0), 2, axis=1)[:h, :w]
    n = 0.7 * n + 0.3 * rng.standard_normal((h, w)).astype(np.float32)
    z = z + sigma * n
    fb = np.float32(580.0 * 0.075 * 8.0)  # focal * baseline * subpixel steps
    with np.errstate(divide="ignore"):
        disp = np.where(z > 0, np.round(fb / np.maximum(z, 1e-3)), 0)
        z = np.where(disp > 0, fb / np.maximum(disp, 1), 0).astype(np.float32)
    jump = np.zeros((h, w), dtype=bool)
    dz_x = np.abs(np.diff(depth_m, axis=1)) > 0.04 * np.maximum(depth_m[:, 1:], depth_m[:, :-1])
    dz_y = np.abs(np.diff(depth_m, axis=0)) > 0.04 * np.maximum(depth_m[1:], depth_m[:-1])
    jump[:, 1:] |= dz_x
    jump[:, :-1] |= dz_x
    jump[1:] |= dz_y
    jump[:-1] |= dz_y
    drop = (jump & (rng.random((h, w)) < 0.6)) | (rng.random((h, w)) < 0.005)
    z[~valid | drop] = 0.0
    return z.astype(np.float32)
