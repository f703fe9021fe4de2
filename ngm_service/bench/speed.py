"""``ngm-bench speed``: training and SDF throughput, keyframe ingest, graph-update apply time,
memory.

Per profile (``--profiles cpu,paper``):

* training: median ``Trainer.step`` time and points/s after warm-up (the machinery of
  ``ngm_service.training.bench_step``: analytic box room, compiled path ready before timing);
* SDF: blended queries without gradient, ``Mapper.sdf`` among 60 fields (``bench.sdf_speed``);
* ingest: ``Mapper.add_keyframe`` of 640x480 box-room keyframes (the first one creates most
  fields and is reported apart; the median is over the others);
* memory: bytes per field slot (parameters + Adam moments + per-slot buffers, from
  ``FieldBank.memory_mb() / capacity``) and, with the fields per m² of GT surface of earlier
  ``ngm-bench quality`` runs, MiB per m² of observed surface.

Once: ``Mapper.apply_graph_update`` time against the number of fields (``--fields``), the fields
created directly in the bank with parents spread round-robin over ``--graph-keyframes``
keyframes, every update moving every keyframe (so every field). Apply touches poses, parents and
serials only, so that bank uses a minimal encoding table (its size does not enter the timing and
10,000 full fields would need ~15 GB).
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ngm_service.bench.sdf_speed import sdf_speed

DEFAULT_FIELDS = "100,1000,10000"


def add_speed_parser(sub: Any) -> None:
    """Register ``ngm-bench speed`` on the subparsers object ``sub``."""
    p = sub.add_parser("speed", help="training, ingest, graph-update and memory micro-benchmarks")
    p.add_argument("--profiles", default="cpu,paper", help="comma-separated settings profiles")
    p.add_argument("--config", type=Path, default=None, help="extra settings YAML (all profiles)")
    p.add_argument("--steps", type=int, default=15, help="timed training steps per profile")
    p.add_argument("--warmup", type=int, default=3, help="untimed training steps first")
    p.add_argument("--sdf-fields", type=int, default=60, help="fields of the SDF bench")
    p.add_argument("--sdf-sizes", default="1000,100000,1000000", help="SDF query sizes, points")
    p.add_argument("--ingest-keyframes", type=int, default=8, help="640x480 keyframes added")
    p.add_argument("--fields", default=DEFAULT_FIELDS, help="field counts of the update bench")
    p.add_argument("--graph-keyframes", type=int, default=200, help="keyframes of that bench")
    p.add_argument("--updates", type=int, default=10, help="timed graph updates per count")
    p.add_argument("--device", default=None, help="auto, cpu or cuda (default: the profile's)")
    p.add_argument("--json", action="store_true", help="print the record as one JSON line")
    p.add_argument("--no-record", action="store_true", help="do not append to the results file")
    p.add_argument(
        "--results-dir",
        type=Path,
        default=None,
        help="where <date>-speed.json is appended and quality records are read",
    )
    p.set_defaults(run=main)


def _ints(text: str, name: str) -> list[int]:
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise SystemExit(f"{name} must be comma-separated integers, got {text!r}") from exc
    if not values or min(values) < 1:
        raise SystemExit(f"{name} needs positive integers, got {text!r}")
    return values


def setup_profile(
    profile: str, config: Path | None = None, device: str | None = None, seed: int = 0
) -> tuple[Any, Any]:
    """Settings of ``profile`` (+ YAML ``config``) and the chosen torch device (threads and
    malloc set up)."""
    import torch

    from ngm_service.config import load_settings
    from ngm_service.core.device import choose_device

    overrides: dict[str, Any] = {"seed": seed}
    if device:
        overrides["device"] = device
    settings = load_settings(profile, config, **overrides)
    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    dev = choose_device(settings.device)
    if dev.type == "cpu":
        from ngm_service.training.allocator import tune_glibc_malloc

        tune_glibc_malloc()
    return settings, dev


def training_speed(settings: Any, device: Any, steps: int, warmup: int) -> dict[str, Any]:
    """Median training-step time and points/s of the profile's batch (see ``bench_step``)."""
    from ngm_service.training.bench_step import measure_step_throughput

    return measure_step_throughput(settings.map, settings.training, steps, warmup, device)


def ingest_speed(settings: Any, device: Any, keyframes: int) -> dict[str, Any]:
    """``Mapper.add_keyframe`` wall and process-CPU time of 640x480 keyframes yawing round a box
    room. One untimed keyframe into a throw-away mapper first, so that lazy imports and first-use
    allocations are not charged to the timed ones."""
    from ngm_service.engine.mapper import Mapper
    from ngm_service.training.bench_step import box_room_keyframes

    if keyframes < 2:
        raise ValueError(f"ingest keyframes must be >= 2 (first one apart), got {keyframes}")
    frames = box_room_keyframes(keyframes, 640, 480)
    Mapper.from_settings(settings, device).add_keyframe(frames[0])
    mapper = Mapper.from_settings(settings, device)
    ms, cpu_ms, added = [], [], []
    for kf in frames:
        t0, c0 = time.perf_counter(), time.process_time()
        res = mapper.add_keyframe(kf)
        ms.append(1e3 * (time.perf_counter() - t0))
        cpu_ms.append(1e3 * (time.process_time() - c0))
        added.append(len(res.fields_added))
    return {
        "keyframes": keyframes,
        "first_ms": ms[0],
        "first_fields_added": added[0],
        "median_ms": statistics.median(ms[1:]),
        "max_ms": max(ms[1:]),
        "median_cpu_ms": statistics.median(cpu_ms[1:]),
        "fields": mapper.status().fields,
    }


def memory_per_field(settings: Any, device: Any) -> dict[str, float]:
    """Bytes per field slot of the profile's bank: parameters, Adam moments, everything."""
    from ngm_service.map.field_bank import FieldBank

    bank = FieldBank(settings.map, device)
    params = sum(v[0].numel() * v.element_size() for v in bank.params.values())
    moments = sum(m[0].numel() * m.element_size() * 2 for m, _ in bank.moments.values())
    total = bank.memory_mb() * 2**20 / bank.capacity
    return {
        "params_kib": params / 2**10,
        "moments_kib": moments / 2**10,
        "slot_kib": total / 2**10,
        "slot_mb": total / 2**20,
    }


def _update_bank_settings(settings: Any) -> Any:
    """``settings`` with the smallest encoding (apply never reads the tables) and eager code."""
    enc = settings.map.encoding.model_copy(
        update={"levels": 1, "features_per_level": 1, "log2_table_size": 6, "compile": "off"}
    )
    return settings.model_copy(update={"map": settings.map.model_copy(update={"encoding": enc})})


def _yaw(T: np.ndarray, angle_rad: float, shift_m: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    R = np.array([[c, -s, 0.0, shift_m], [s, c, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0, 0, 0, 1.0]])
    return R @ T


def graph_update_speed(
    settings: Any, device: Any, n_fields: int, n_keyframes: int, updates: int
) -> dict[str, Any]:
    """Median ``Mapper.apply_graph_update`` time with ``n_fields`` fields, all moved each time.

    The fields are created directly in the bank (random centres in a 20 x 20 x 3 m box) with
    parents round-robin over ``n_keyframes`` keyframes that carry empty 8x6 images. The first
    update (lazy attachment of the new fields) is untimed.
    """
    from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe
    from ngm_service.engine.mapper import Mapper

    if updates < 1 or n_keyframes < 1:
        raise ValueError(f"updates and keyframes must be >= 1, got {updates}, {n_keyframes}")
    mapper = Mapper.from_settings(_update_bank_settings(settings), device)
    k = Intrinsics(4.0, 4.0, 3.5, 2.5, 8, 6)
    rgb, depth = np.zeros((6, 8, 3), np.uint8), np.zeros((6, 8), np.float32)
    poses = {}
    for kid in range(n_keyframes):
        T = np.eye(4)
        T[:3, 3] = (0.1 * kid, 0.0, 1.5)
        poses[kid] = T
        mapper.add_keyframe(Keyframe(kid, float(kid), rgb, depth, k, T))
    rng = np.random.default_rng(0)
    import torch

    centres = torch.from_numpy(rng.uniform([-10, -10, 0], [10, 10, 3], (n_fields, 3)))
    mapper.bank.add_fields(centres.float(), np.arange(n_fields) % n_keyframes)
    ms, moved = [], 0
    for seq in range(updates + 1):
        new = {kid: _yaw(T, 1e-3 * (seq + 1), 1e-3 * (seq + 1)) for kid, T in poses.items()}
        res = mapper.apply_graph_update(GraphUpdate(seq + 1, new))
        if seq:  # the first one also attaches the directly created fields
            ms.append(1e3 * res.apply_s)
            moved = len(res.fields_moved)
    return {
        "fields": n_fields,
        "keyframes": n_keyframes,
        "updates": updates,
        "moved": moved,
        "median_ms": statistics.median(ms),
        "min_ms": min(ms),
        "max_ms": max(ms),
    }


def surface_density(results_dir: Path) -> list[dict[str, Any]]:
    """Fields per m² of GT mesh surface, from the newest GT-pose quality record of each scene.

    The GT mesh area bounds the observed surface from above (trajectories see most of it), so
    fields per m² here is a lower bound. Scenes whose mesh cannot be opened are left out.
    """
    import trimesh

    from ngm_service.bench.baselines.results import load_results
    from ngm_service.datasets import open_dataset

    latest: dict[str, dict[str, Any]] = {}
    for rec in load_results(results_dir).get("quality", []):
        if rec.get("poses") == "gt" and not rec.get("truncated") and rec.get("fields"):
            latest[str(rec["scene"])] = rec  # records are sorted oldest first
    out = []
    for scene, rec in latest.items():
        try:
            mesh = trimesh.load(open_dataset(scene).gt_mesh_path, force="mesh", process=False)
        except (OSError, ValueError) as exc:
            print(f"speed: no GT mesh for {scene}: {exc}", file=sys.stderr)
            continue
        area = float(mesh.area)
        out.append(
            {
                "scene": scene,
                "profile": rec.get("profile"),
                "fields": int(rec["fields"]),
                "gt_area_m2": area,
                "fields_per_m2": int(rec["fields"]) / area,
                "quality_timestamp": rec.get("timestamp"),
            }
        )
    return out


def run_speed(args: argparse.Namespace) -> dict[str, Any]:
    """Run every measurement described by parsed ``ngm-bench speed`` arguments."""
    from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR

    profiles = [p.strip() for p in args.profiles.split(",") if p.strip()]
    if not profiles:
        raise SystemExit("--profiles needs at least one profile name")
    field_counts = _ints(args.fields, "--fields")
    results_dir = Path(args.results_dir or DEFAULT_RESULTS_DIR)
    t0 = time.perf_counter()
    per_profile: dict[str, Any] = {}
    device = None
    for name in profiles:
        settings, device = setup_profile(name, args.config, args.device)
        _log(f"{name}: training on {device}")
        train = training_speed(settings, device, args.steps, args.warmup)
        _log(f"{name}: step {train['step_ms']:.0f} ms, {train['points_per_s']:.0f} points/s")
        sdf = sdf_speed(
            settings, device, args.sdf_fields, tuple(_ints(args.sdf_sizes, "--sdf-sizes"))
        )
        _log(
            f"{name}: SDF "
            + ", ".join(f"{r['points']}: {r['points_per_s']:.0f}/s" for r in sdf["sizes"])
        )
        per_profile[name] = {
            "device": str(device),
            "training": train,
            "sdf": sdf,
            "ingest_640x480": ingest_speed(settings, device, args.ingest_keyframes),
            "memory_per_field": memory_per_field(settings, device),
        }
    settings, device = setup_profile(profiles[0], args.config, args.device)
    updates = []
    for n in field_counts:
        updates.append(graph_update_speed(settings, device, n, args.graph_keyframes, args.updates))
        _log(f"graph update, {n} fields: {updates[-1]['median_ms']:.1f} ms")
    surface = surface_density(results_dir)
    for row in surface:
        row["mb_per_m2"] = {
            p: row["fields_per_m2"] * v["memory_per_field"]["slot_mb"]
            for p, v in per_profile.items()
        }
    return {
        "bench": "speed",
        "device": str(device),
        "profiles": per_profile,
        "graph_update": updates,
        "surface": surface,
        "wall_s": time.perf_counter() - t0,
    }


def _log(msg: str) -> None:
    print(f"speed: {msg}", file=sys.stderr, flush=True)


def main(args: argparse.Namespace) -> int:
    """``ngm-bench speed``: run, append to ``<date>-speed.json``, print JSON."""
    from ngm_service.bench.baselines.results import DEFAULT_RESULTS_DIR, append_result

    record = run_speed(args)
    if not args.no_record:
        path = append_result("speed", record, Path(args.results_dir or DEFAULT_RESULTS_DIR))
        _log(f"appended to {path}")
    print(json.dumps(record) if args.json else json.dumps(record, indent=1))
    return 0
