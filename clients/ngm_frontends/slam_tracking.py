"""Frame-to-keyframe RGB-D odometry for ``ngm-slam``, on Open3D's tensor pipeline.

A frame is tracked against the current keyframe with
``open3d.t.pipelines.odometry.rgbd_odometry_multi_scale``, first a coarse fit with its
photometric term alone, then the hybrid photometric + geometric term from there (three
pyramid levels each), at a reduced resolution (640x480 input tracked at 320x240: about 4x
cheaper, and the map is built from the full-resolution keyframes anyway), starting from a
constant-velocity guess. The hybrid fit alone has a narrow basin: from guesses 1 degree off
it slid 2-25 cm in views of one striped or checkered wall, and the noisy 4-room apartment's
ATE was 62 cm (0.4 cm with the coarse fit first; a point-to-plane coarse fit gave 1.0 cm,
sliding along the walls it sees). The fit is judged by its fitness (the share of pixels with a valid
correspondence) and inlier RMSE; a poor fit (or one Open3D gives up on: too few
correspondences for its 6x6 system) is retried from the pose that ORB features and
PnP-RANSAC give (``slam_features``: a motion too fast for the dense fit to converge from the
guess), then, when that is unsure too, from the identity (a jerk that the velocity guess got
wrong), before the frame counts as not tracked.

Frames of reference: ``T_K_F`` maps points of frame F into keyframe K (Open3D's
``source_to_target`` with the frame as source), camera axes x right, y down, z forward.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from ngm_service.datasets.se3 import rotation_angle_deg


@dataclass(frozen=True)
class TrackingConfig:
    """Odometry settings.

    Attributes:
        max_width: Frames are reduced by an integer factor to at most this width.
        threads: OpenMP threads of Open3D's fits in each thread that tracks
            (``limit_openmp_threads``; 0: Open3D's default, one per core). Beside a service
            on the same two cores one thread tracked 16.6 frames/s and two 2.7 (a parallel
            region waits for its slowest thread, the one sharing a core); alone, two are
            faster (38 against 27.5 frames/s).
        depth_max_m: Depth beyond this is ignored.
        min_fitness: Below this share of pixels with a correspondence the fit is poor.
        max_rmse_m: Above this inlier RMSE (metres) the fit is poor.
        coarse_method: Open3D's ``Method`` of the fit that runs first (``Intensity``: the
            photometric term alone, whose basin is wider than the hybrid term's;
            ``PointToPlane`` measured worse, see the module docstring).
        coarse_iterations: Its iterations per pyramid level (empty: no coarse fit; it
            converges within these on the synthetic scenes, 20/10/5 gave the same poses).
        iterations: Gauss-Newton iterations per pyramid level (Open3D's order) of the
            hybrid fit that refines it.
        depth_outlier_m: Open3D's ``depth_outlier_trunc``: correspondences farther apart are
            not used.
        min_pnp_inliers: Fewest PnP inliers for the feature fallback to restart from.
        sure_fitness: A good fit of lower fitness is checked against the other starts too:
            the second frame of the noisy 3-room apartment, tracked from the identity (no
            velocity yet) across a 6 degree turn, stopped 6.5 degrees wrong at fitness 0.32
            and RMSE 11 mm, good enough by the two bounds above, and the whole path was
            turned by it; from the PnP pose the fit is right (fitness 0.6, RMSE 0.2 mm).
        max_jump_m, max_jump_deg: A fit farther than this from its guess is checked against
            the other starts.
    """

    max_width: int = 320
    threads: int = 1
    depth_max_m: float = 6.0
    min_fitness: float = 0.3
    max_rmse_m: float = 0.05
    coarse_method: str = "Intensity"
    coarse_iterations: tuple[int, ...] = (10, 6, 4)
    iterations: tuple[int, ...] = (4, 3, 2)
    depth_outlier_m: float = 0.07
    min_pnp_inliers: int = 12
    sure_fitness: float = 0.5
    max_jump_m: float = 0.05
    max_jump_deg: float = 3.0


@dataclass
class TrackFrame:
    """A frame prepared for tracking (at the tracked resolution).

    Attributes:
        rgbd: ``open3d.t.geometry.RGBDImage`` (colour float32 in [0, 1], depth metres).
        color: float32 ``[h, w, 3]`` colour in [0, 1].
        depth_m: float32 ``[h, w]`` depth (0 = missing).
        K: float64 ``[3, 3]`` intrinsics at that resolution.
        features: ORB features (``slam_features``), computed when first needed.
    """

    rgbd: Any
    color: np.ndarray
    depth_m: np.ndarray
    K: np.ndarray
    features: Any = None


@dataclass(frozen=True)
class Odometry:
    """One tracking result.

    Attributes:
        T_K_F: float64 ``[4, 4]`` frame to keyframe.
        fitness: Share of the frame's pixels with a correspondence.
        rmse_m: Inlier RMSE, metres.
        ok: The fit passed the thresholds.
    """

    T_K_F: np.ndarray
    fitness: float
    rmse_m: float
    ok: bool


def reduce(
    rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray, max_width: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``rgb`` (uint8 ``[H, W, 3]``), depth and intrinsics reduced by the smallest integer
    factor that gives at most ``max_width`` pixels across: colour by block means, depth by
    the block's nearest-to-centre pixel (means would blend foreground and background)."""
    H, W = depth_m.shape
    f = max(1, -(-W // max_width))
    if f == 1:
        return rgb.astype(np.float32) / 255.0, depth_m.astype(np.float32), K.astype(np.float64)
    h, w = H // f, W // f
    color = _block_means(np.ascontiguousarray(rgb[: h * f, : w * f], np.float32), f)
    depth = np.ascontiguousarray(depth_m[f // 2 : h * f : f, f // 2 : w * f : f], np.float32)
    Kr = K.astype(np.float64).copy()
    Kr[0, 0], Kr[1, 1] = K[0, 0] / f, K[1, 1] / f
    # pixel centres: full-res pixel x lies at reduced (x + 0.5) / f - 0.5; depth samples the
    # pixel f // 2 of each block, a shift of at most half a full-res pixel (ignored)
    Kr[0, 2], Kr[1, 2] = (K[0, 2] + 0.5) / f - 0.5, (K[1, 2] + 0.5) / f - 0.5
    return np.ascontiguousarray(color / 255.0, np.float32), depth, Kr


def _block_means(image: np.ndarray, f: int) -> np.ndarray:
    """float32 ``[H / f, W / f, 3]`` means of the ``f`` x ``f`` blocks of ``image`` (OpenCV's
    area resize is exactly that for an integer factor, ~0.3 ms at 640x480 against 8 ms for
    numpy's mean over a reshaped view)."""
    h, w = image.shape[0] // f, image.shape[1] // f
    try:
        import cv2
    except ImportError:
        return image.reshape(h, f, w, f, 3).mean(axis=(1, 3))
    return cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA)


def limit_openmp_threads(threads: int) -> bool:
    """Make Open3D's parallel regions started from the calling thread use ``threads``
    threads (0: leave the default); False where ``libgomp`` is not found.

    Open3D sizes a region by the thread's OpenMP setting only while ``OMP_NUM_THREADS`` is
    set, else by the physical cores whatever the setting: the variable is set where missing,
    to OpenMP's default as this thread had it, which changes nothing else in the process
    (a service a benchmark starts gets the variable as it was, ``ngm-bench slam``)."""
    if threads <= 0:
        return False
    import ctypes
    import os

    try:
        gomp = ctypes.CDLL("libgomp.so.1")
        os.environ.setdefault("OMP_NUM_THREADS", str(int(gomp.omp_get_max_threads())))
        gomp.omp_set_num_threads(int(threads))
    except (OSError, AttributeError):
        return False
    return True


def set_process_openmp_threads(threads: int) -> str | None:
    """Give this process ``threads`` OpenMP threads by default (``OMP_NUM_THREADS``) unless
    the variable is set already; returns the value it had (None: unset) for the child
    processes that must not inherit it (a service started beside the front-end).

    Call it first thing in a front-end's process: OpenMP reads the variable once, when it
    loads (with torch, numba or Open3D), and ``limit_openmp_threads`` alone reaches only the
    threads that call it (beside a service, Open3D's own worker threads kept two: 5.7
    frames/s tracked at 30 Hz, against 16.5 with the variable set at start, measured).
    """
    import os

    before = os.environ.get("OMP_NUM_THREADS")
    if threads > 0 and before is None:
        os.environ["OMP_NUM_THREADS"] = str(int(threads))
    return before


class Tracker:
    """RGB-D odometry between prepared frames (see the module docstring).

    Args:
        cfg: Settings.

    Raises:
        ImportError: Open3D or OpenCV is not installed (``pip install
            'neural-graph-map[slam]'``).
    """

    def __init__(self, cfg: TrackingConfig | None = None):
        import open3d as o3d

        from ngm_frontends.slam_features import FeatureTools

        self.cfg = cfg or TrackingConfig()
        limit_openmp_threads(self.cfg.threads)  # the thread that builds a tracker tracks
        self.features = FeatureTools()
        self._o3d = o3d
        od = o3d.t.pipelines.odometry
        self._criteria = [od.OdometryConvergenceCriteria(int(i)) for i in self.cfg.iterations]
        self._criteria_coarse = [
            od.OdometryConvergenceCriteria(int(i)) for i in self.cfg.coarse_iterations
        ]
        self._coarse = getattr(od.Method, self.cfg.coarse_method)
        self._params = od.OdometryLossParams(depth_outlier_trunc=self.cfg.depth_outlier_m)

    def prepare(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray) -> TrackFrame:
        """A frame at the tracked resolution (``K`` float ``[3, 3]`` of the input)."""
        color, depth, Kr = reduce(rgb, depth_m, K, self.cfg.max_width)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0).astype(np.float32)
        img = self._o3d.t.geometry
        rgbd = img.RGBDImage(img.Image(color), img.Image(depth))
        return TrackFrame(rgbd, color, depth, Kr)

    def track(self, frame: TrackFrame, keyframe: TrackFrame, T_K_F_guess: np.ndarray) -> Odometry:
        """Odometry of ``frame`` against ``keyframe`` from a guess. A poor fit, one of low
        overlap (below ``sure_fitness``), or one that lands far from the guess (dense odometry
        can slide to a wrong pose with a good-looking fit, e.g. along the walls of a bare
        room), is retried from the PnP pose of their features, and only when that too is
        unsure, from the identity; the good fit of lowest RMSE wins.

        PnP comes first because it does not depend on the guess: behind the camera's rate,
        frames 4-5 apart turned 10-20 degrees away from a constant-velocity guess, the
        identity never helped, and two extra dense fits a frame made the tracker fall
        further behind (7 fps at 30 Hz, measured)."""
        first = self.fit(frame, keyframe, T_K_F_guess)
        if self.sure(first, T_K_F_guess):
            return first
        tried = [first]
        f = self.features
        start, inliers = f.pnp(f.of(keyframe), f.of(frame), frame.K)
        if inliers >= self.cfg.min_pnp_inliers:
            tried.append(self.fit(frame, keyframe, start))
            if self.sure(tried[-1], start) and tried[-1].rmse_m <= first.rmse_m:
                return tried[-1]
        if not np.allclose(T_K_F_guess, np.eye(4)):
            tried.append(self.fit(frame, keyframe, np.eye(4)))
        good = [o for o in tried if o.ok]
        if good:
            return min(good, key=lambda o: (o.rmse_m, -o.fitness))
        return max(tried, key=lambda o: o.fitness)

    def sure(self, odo: Odometry, start: np.ndarray) -> bool:
        """A good fit of enough overlap that stayed near where it started."""
        return bool(
            odo.ok and odo.fitness >= self.cfg.sure_fitness and not self._jumped(odo.T_K_F, start)
        )

    def _jumped(self, T: np.ndarray, guess: np.ndarray) -> bool:
        """Whether a fit moved farther from its guess than ``max_jump_m`` / ``max_jump_deg``."""
        D = np.linalg.inv(guess) @ T
        turned = float(rotation_angle_deg(D[:3, :3]))
        return bool(
            np.linalg.norm(D[:3, 3]) > self.cfg.max_jump_m or turned > self.cfg.max_jump_deg
        )

    def fit(self, frame: TrackFrame, keyframe: TrackFrame, T_init: np.ndarray) -> Odometry:
        """One dense fit of ``frame`` to ``keyframe`` from ``T_init`` (``T_K_F``): coarse,
        then hybrid from there.

        A view of little more than one wall leaves a coarse fit free to slide along it (a
        point-to-plane one went 20-30 cm from a guess 1 mm off on a checkered wall, where
        the photometric term then locks onto the wrong square). When it moved farther than
        a jump, the hybrid fit also runs from the guess itself, and the smaller inlier RMSE
        wins (the slid fits measured 1-3 mm against 0.1 mm)."""
        T_init = np.asarray(T_init, np.float64)
        starts = [T_init]
        if self._criteria_coarse:
            try:
                coarse = self._solve(frame, keyframe, T_init, self._criteria_coarse, self._coarse)
                T_c = coarse.transformation.numpy().astype(np.float64)
                if np.isfinite(T_c).all():
                    starts = [T_c] + ([T_init] if self._jumped(T_c, T_init) else [])
            except RuntimeError:  # too few correspondences: the hybrid term alone may hold
                pass
        fits = [self._hybrid(frame, keyframe, T) for T in starts]
        return min(fits, key=lambda o: (not o.ok, o.rmse_m))

    def _hybrid(self, frame: TrackFrame, keyframe: TrackFrame, T_init: np.ndarray) -> Odometry:
        cfg, method = self.cfg, self._o3d.t.pipelines.odometry.Method
        try:
            result = self._solve(frame, keyframe, T_init, self._criteria, method.Hybrid)
        except RuntimeError:  # "Singular 6x6 linear system": too few correspondences
            return Odometry(T_init, 0.0, float("inf"), False)
        T = result.transformation.numpy().astype(np.float64)
        fitness, rmse = float(result.fitness), float(result.inlier_rmse)
        ok = bool(np.isfinite(T).all() and fitness >= cfg.min_fitness and rmse <= cfg.max_rmse_m)
        return Odometry(T, fitness, rmse, ok)

    def _solve(self, frame: TrackFrame, keyframe: TrackFrame, T_init: np.ndarray,
               criteria: list, method: Any) -> Any:  # fmt: skip
        o3d = self._o3d
        return o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
            frame.rgbd,
            keyframe.rgbd,
            o3d.core.Tensor(keyframe.K),
            o3d.core.Tensor(T_init),
            1.0,
            self.cfg.depth_max_m,
            criteria,
            method,
            self._params,
        )

    def information(self, frame: TrackFrame, keyframe: TrackFrame, T_K_F: np.ndarray) -> np.ndarray:
        """float64 ``[6, 6]`` information matrix of an odometry edge (Open3D's, from the
        depth correspondences within 3 cm)."""
        o3d = self._o3d
        info = o3d.t.pipelines.odometry.compute_odometry_information_matrix(
            frame.rgbd.depth,
            keyframe.rgbd.depth,
            o3d.core.Tensor(keyframe.K),
            o3d.core.Tensor(np.asarray(T_K_F, np.float64)),
            0.03,
            1.0,
            self.cfg.depth_max_m,
        )
        return info.numpy().astype(np.float64)
