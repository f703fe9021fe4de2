"""Training-step throughput on a synthetic box room (for ``ngm-bench speed`` and profiling).

``python -m ngm_service.training.bench_step --fields 8 --rays 512 --steps 20`` prints one JSON
object. The scene is rendered analytically here (no dataset dependency): a camera inside an
axis-aligned 4 x 3 x 2.5 m room, depth by ray/box intersection, smooth procedural colour.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time

import numpy as np
import torch

from ngm_service.core.geometry import backproject_depth
from ngm_service.core.types import Intrinsics, Keyframe
from ngm_service.map import cpu_kernels
from ngm_service.map.anchoring import Anchors
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.instantiation import instantiate_fields
from ngm_service.training.allocator import tune_glibc_malloc
from ngm_service.training.config import TrainingConfig
from ngm_service.training.trainer import Trainer

ROOM_M = np.array([4.0, 3.0, 2.5])


def box_room_keyframes(n: int = 8, width: int = 160, height: int = 120) -> list[Keyframe]:
    """``n`` keyframes from the room centre, yawing around (analytic ray/box depth)."""
    f = width / 2.0
    k = Intrinsics(f, f, (width - 1) / 2, (height - 1) / 2, width, height)
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    d_C = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u, float)], -1)
    out = []
    for i in range(n):
        yaw = 2 * math.pi * i / n
        z = np.array([math.cos(yaw), math.sin(yaw), -0.1])
        z /= np.linalg.norm(z)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T = np.eye(4)
        T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, ROOM_M / 2
        d_W = d_C @ T[:3, :3].T
        with np.errstate(divide="ignore"):
            t = np.where(d_W > 0, (ROOM_M - T[:3, 3]) / d_W, -T[:3, 3] / d_W)
        depth = t.min(-1).astype(np.float32)  # the ray parameter is z-depth (d_C.z = 1)
        p_W = T[:3, 3] + depth[..., None] * d_W
        rgb = (255 * (0.5 + 0.4 * np.sin(1.7 * p_W + [0.0, 1.0, 2.0]))).astype(np.uint8)
        out.append(Keyframe(i, float(i), rgb, depth, k, T))
    return out


class ArraySource:
    """Minimal in-memory :class:`KeyframeSource` (training must not import storage)."""

    def __init__(self, keyframes: list[Keyframe]) -> None:
        self._rgb = torch.from_numpy(np.stack([k.rgb for k in keyframes]))
        self._depth = torch.from_numpy(np.stack([k.depth_m for k in keyframes]))
        self._T = torch.from_numpy(np.stack([k.T_W_C for k in keyframes])).float()
        self._intr = torch.tensor(
            [
                [k.intrinsics.fx, k.intrinsics.fy, k.intrinsics.cx, k.intrinsics.cy]
                for k in keyframes
            ]
        )
        self._ids = torch.tensor([k.keyframe_id for k in keyframes])
        self.image_hw = tuple(self._depth.shape[1:])
        self.version = 0
        self.depth_unit_m = 0.0  # float metres

    def rows(self, slots):
        return slots

    def image_tables(self):
        return self._rgb, self._depth

    def row_generations(self):
        return dict.fromkeys(range(len(self._ids)), 0)

    def __len__(self) -> int:
        return len(self._ids)

    def slots(self):
        return torch.arange(len(self._ids))

    def slot_ids(self, slots):
        return self._ids[slots]

    def poses_W_C(self, slots):
        return self._T[slots]

    def intrinsics(self, slots):
        return self._intr[slots]

    def depth_at(self, slots, v, u):
        return self._depth[slots, v, u]

    def rgb_at(self, slots, v, u):
        return self._rgb[slots, v, u].float() / 255.0


def build_map(map_cfg: MapConfig, keyframes: list[Keyframe], device: torch.device):
    """Bank, anchors and keyframe source with the fields the keyframes instantiate."""
    bank = FieldBank(map_cfg, device, seed=0)
    anchors = Anchors(bank, map_cfg.parent_rule)
    store = ArraySource(keyframes)
    rng = np.random.default_rng(0)
    for kf in keyframes:
        anchors.add_keyframe(kf.keyframe_id, kf.T_W_C, kf.depth_m, kf.intrinsics)
        it = kf.intrinsics
        intr = torch.tensor([it.fx, it.fy, it.cx, it.cy])
        pts = backproject_depth(
            torch.from_numpy(kf.depth_m), intr, torch.from_numpy(kf.T_W_C), 0.05, 10.0
        )
        instantiate_fields(bank, anchors, kf.keyframe_id, pts, rng)
    return bank, anchors, store


def _median_time(fn, steps: int, sync) -> tuple[float, float]:
    """Median wall and process-CPU seconds of ``fn`` (CPU time is robust to contention)."""
    wall, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(wall), statistics.median(cpu)


def machine_calibration() -> dict:
    """Reference speeds measured now, to judge contention (notes/cpu_perf.md §2, quiet machine:
    1-D gather 0.76 ns/element from a 16 KB table, sgemm 161 GFLOP/s, both on one thread)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        table = torch.randn(4096)
        idx = torch.randint(0, 4096, (4_000_000,), dtype=torch.int32)
        a = torch.randn(1024, 1024)
        table.index_select(0, idx), a @ a
        gather_s = min(
            _median_time(lambda: table.index_select(0, idx), 1, lambda: None)[0] for _ in range(3)
        )
        gemm_s = min(_median_time(lambda: a @ a, 1, lambda: None)[0] for _ in range(3))
    finally:
        torch.set_num_threads(threads)
    return {"gather_ns": 1e9 * gather_s / idx.numel(), "sgemm_gflops": 2 * 1024**3 / gemm_s / 1e9}


def measure_step_throughput(
    map_cfg: MapConfig | None = None,
    train_cfg: TrainingConfig | None = None,
    steps: int = 20,
    warmup: int = 3,
    device: str | torch.device = "cpu",
) -> dict:
    """Median time and points/s of training steps.

    Args:
        map_cfg: Map settings (default: paper values, compile auto).
        train_cfg: Batch (default: 8 fields x 512 rays x 24 samples, the ``cpu`` profile).
        steps: Timed steps per measurement.
        warmup: Untimed steps first (includes the torch.compile cold start).
        device: Torch device.

    Returns:
        Dict with ``points`` per step, ``step_ms`` / ``points_per_s`` for the full
        ``Trainer.step`` (sampling + forward + backward + Adam) and ``update_ms`` /
        ``update_points_per_s`` for forward + backward + Adam on a fixed batch, medians, the
        process CPU time of both (``step_cpu_ms``, ``update_cpu_ms``; robust to other load),
        plus ``compile_active``, ``warmup_s``, ``fields``, ``threads`` and, on CPU, the
        :func:`machine_calibration` taken just before (``calib_gather_ns``,
        ``calib_sgemm_gflops``).
    """
    device = torch.device(device)
    calibration = machine_calibration() if device.type == "cpu" else {}
    if device.type == "cpu":  # as a service's Mapper does: the prior's numba read
        cpu_kernels.prepare()
    map_cfg = map_cfg or MapConfig()
    train_cfg = train_cfg or TrainingConfig(fields_per_step=8, rays_per_field=512)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    bank, _, store = build_map(map_cfg, box_room_keyframes(), device)
    trainer = Trainer(bank, map_cfg, train_cfg, device)
    t0 = time.perf_counter()
    for _ in range(warmup):
        trainer.step(store)
    trainer.wait_compiled()  # background compiles of the batch shape
    trainer.step(store)
    trainer.step(store)
    sync()
    warmup_s = time.perf_counter() - t0
    step_s, step_cpu = _median_time(lambda: trainer.step(store), steps, sync)
    batch = trainer.sample(store)
    upd_s, upd_cpu = _median_time(lambda: trainer.step_on(batch), steps, sync)
    pts = trainer.points_per_step
    return {
        "device": str(device),
        "encoding": map_cfg.encoding.kind,
        "fields_per_step": train_cfg.fields_per_step,
        "rays_per_field": train_cfg.rays_per_field,
        "points": pts,
        "step_ms": 1e3 * step_s,
        "points_per_s": pts / step_s,
        "update_ms": 1e3 * upd_s,
        "update_points_per_s": pts / upd_s,
        "step_cpu_ms": 1e3 * step_cpu,
        "update_cpu_ms": 1e3 * upd_cpu,
        "compile_active": bank.encoding.compile_active,
        "warmup_s": warmup_s,
        "fields": int(bank.alive.sum()),
        "threads": torch.get_num_threads(),
        **{f"calib_{k}": v for k, v in calibration.items()},
    }


def main(argv: list[str] | None = None) -> None:
    """CLI: print :func:`measure_step_throughput` as JSON."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fields", type=int, default=8)
    ap.add_argument("--rays", type=int, default=512)
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--encoding", default="permutohedral", choices=["permutohedral", "hashgrid"])
    ap.add_argument("--compile", default="auto", choices=["auto", "on", "off"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--no-tune-malloc", action="store_true", help="keep glibc's defaults")
    a = ap.parse_args(argv)
    if not a.no_tune_malloc:
        tune_glibc_malloc()
    map_cfg = MapConfig(encoding=EncodingConfig(kind=a.encoding, compile=a.compile))
    train_cfg = TrainingConfig(fields_per_step=a.fields, rays_per_field=a.rays)
    print(json.dumps(measure_step_throughput(map_cfg, train_cfg, a.steps, device=a.device)))


if __name__ == "__main__":
    main()
