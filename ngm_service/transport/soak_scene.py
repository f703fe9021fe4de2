"""The soak's scene: a long wall the camera travels along (the map grows), then revisits.

The wall is the plane z = ``WALL_Z_M`` of the world, striped along x (the stripes are fixed to
the wall, so every keyframe agrees with every other). The camera sits at (x, 0, 0) and looks
along +z. For the first ``growth_keyframes`` keyframes x advances by ``step_m`` per keyframe:
each one shows wall that no earlier one saw, and the service keeps adding fields. Afterwards x
goes back and forth over the stretch already travelled: keyframes keep arriving (new ids, the
store and the log keep growing), the fields do not. Everything is deterministic in the index.

The oracle (:func:`answer_is_wrong`) knows the truth everywhere: signed distance
``WALL_Z_M - z`` in front of the wall, and nothing observed 60 m away from it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WALL_Z_M = 2.0
FAR_POINTS = 8
"""Query points 60 m away from everything (must be unobserved), after the wall's points."""
MAX_STEP_M = 0.05
"""Longest camera move between keyframes (the view is 2.5 m wide at 160x120)."""


@dataclass(frozen=True)
class Corridor:
    """Camera path along the wall (see the module docstring).

    Args:
        growth_keyframes: Keyframes of the growth phase (the map grows while they arrive).
        step_m: Camera move per keyframe, metres.
        width: Image width, pixels.
        height: Image height, pixels.
    """

    growth_keyframes: int
    step_m: float
    width: int = 160
    height: int = 120

    @classmethod
    def for_run(
        cls, keyframes: int, growth_fraction: float, length_m: float, size: tuple[int, int]
    ) -> Corridor:
        """The path of a run of ``keyframes``: the first ``growth_fraction`` of them travel
        ``length_m`` (at most ``MAX_STEP_M`` per keyframe, so short runs travel less)."""
        growth = max(2, round(keyframes * growth_fraction))
        return cls(growth, min(MAX_STEP_M, length_m / (growth - 1)), *size)

    @property
    def length_m(self) -> float:
        """Length of wall the growth phase travels (the revisits stay on it)."""
        return self.step_m * (self.growth_keyframes - 1)

    def x_of(self, n: int) -> float:
        """Camera x of keyframe ``n``: forward while growing, then back and forth."""
        last = self.growth_keyframes - 1
        if last <= 0:
            return 0.0
        if n <= last:
            return self.step_m * n
        phase = (n - last) % (2 * last)
        return self.step_m * (last - phase if phase <= last else phase - last)

    def keyframe(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
        """RGB, depth (2 mm noise), ``T_W_C`` and intrinsics of keyframe ``n``."""
        w, h = self.width, self.height
        f = 0.8 * w
        T = np.eye(4)
        T[0, 3] = self.x_of(n)
        u = np.arange(w, dtype=np.float32)[None, :] + T[0, 3] * f / WALL_Z_M
        stripes = ((np.sin(u / 9.0) > 0) * 120 + 60).astype(np.uint8)
        rgb = np.repeat(np.broadcast_to(stripes, (h, w))[..., None], 3, axis=2).copy()
        noise = np.random.default_rng(n).normal(0.0, 0.002, (h, w)).astype(np.float32)
        depth = np.full((h, w), WALL_Z_M, np.float32) + noise
        K = {"fx": f, "fy": f, "cx": (w - 1) / 2, "cy": (h - 1) / 2}
        return rgb, depth, T, {**K, "width": w, "height": h}


def query_points(rng: np.random.Generator, n: int, x_lo: float, x_hi: float) -> np.ndarray:
    """``n`` points within 20 cm of the wall for x in [x_lo, x_hi], then ``FAR_POINTS`` far ones
    (float32 ``[n + FAR_POINTS, 3]``)."""
    near = np.stack(
        [rng.uniform(x_lo, x_hi, n), rng.uniform(-0.5, 0.5, n),
         rng.uniform(WALL_Z_M - 0.2, WALL_Z_M + 0.2, n)], axis=1,
    )  # fmt: skip
    far = np.column_stack(
        [rng.uniform(-1, 1, FAR_POINTS), np.full(FAR_POINTS, 60.0), rng.uniform(-1, 1, FAR_POINTS)]
    )
    return np.concatenate([near, far]).astype(np.float32)


def answer_is_wrong(observed: np.ndarray, sdf_m: np.ndarray, pts: np.ndarray) -> bool:
    """Whether an SDF answer at soak points contradicts the wall: a far point observed, or
    fewer than 90 % of the observed points 3-9 cm from the wall on its side of it."""
    far = slice(len(pts) - FAR_POINTS, None)
    if observed[far].any():
        return True
    truth = WALL_Z_M - pts[:-FAR_POINTS, 2]
    near = observed[:-FAR_POINTS] & (np.abs(truth) > 0.03) & (np.abs(truth) < 0.09)
    if near.sum() < 50:  # too little of the wall mapped yet to judge
        return False
    agree = np.sign(sdf_m[:-FAR_POINTS][near]) == np.sign(truth[near])
    return bool(agree.mean() < 0.9)
