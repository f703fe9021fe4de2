"""Speed of the data layer (issue 6): 640x480 render time and a 300-frame loop with drift.

Run: ``python benchmarks/data_speed.py [--shared ../shared/data]``; prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _render_ms(caster, poses: np.ndarray, intrinsics, n: int = 20) -> dict[str, float]:
    caster.render(poses[0], intrinsics)  # warm-up (BVH build)
    wall, cpu = [], []
    for i in range(n):
        T_W_C = poses[(i * len(poses)) // n]
        t0, c0 = time.perf_counter(), time.process_time()
        caster.render(T_W_C, intrinsics)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {
        "wall_ms_median": 1e3 * float(np.median(wall)),
        "cpu_ms_median": 1e3 * float(np.median(cpu)),
    }


def _loop_s() -> dict[str, float]:
    from ngm_service.datasets import SlamSimConfig, open_dataset, simulate_slam

    t0, c0 = time.perf_counter(), time.process_time()
    ds = open_dataset("synthetic:apartment?seed=0&frames=300&width=640&height=480")
    timeline = simulate_slam(ds, SlamSimConfig(correction="pgo"))
    frames = [ds[i] for i in range(len(ds))]  # every frame rendered
    events = list(timeline)  # the timeline replayed, keyframe images rendered
    return {
        "frames": len(frames),
        "events": len(events),
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - c0,
    }


def main() -> None:
    """Print the render and loop-generation timings as JSON."""
    import trimesh

    from ngm_service.datasets import open_dataset
    from ngm_service.datasets.raycast import RayCaster
    from ngm_service.datasets.replica import ReplicaDataset

    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--shared", type=Path, default=Path("../shared/data"))
    args = p.parse_args()
    out: dict[str, object] = {}
    ds = open_dataset("synthetic:apartment?seed=0&frames=300&width=640&height=480")
    out["render_apartment_640x480"] = _render_ms(ds.scene.raycaster(), ds.poses_W_C, ds.intrinsics)
    office = args.shared / "replica_office0"
    if office.is_dir():
        replica = ReplicaDataset(office, width=640, height=480)
        mesh = trimesh.load(office / "office0_mesh.ply", process=False)
        out["render_office0_640x480"] = _render_ms(
            RayCaster(mesh), replica.poses_W_C, replica.intrinsics
        )
    out["loop_300_frames"] = _loop_s()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
