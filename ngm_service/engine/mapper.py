"""Single-threaded composition of the map: bank, anchors, keyframe store, trainer, queries.

The engine worker and ``ngm-bench`` drive a ``Mapper``; nothing here is thread-safe (one owner).
Ingest is idempotent: keyframes are deduplicated by id and graph updates by ``seq`` (an update
whose seq is not newer than the last applied one is reported as a duplicate and ignored).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Generator
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ngm_service.core.errors import InvalidInput
from ngm_service.core.geometry import backproject_depth
from ngm_service.core.types import (
    GraphUpdate,
    Intrinsics,
    Keyframe,
    MapStatus,
    MeshResult,
    RenderResult,
    SdfResult,
    StepReport,
)
from ngm_service.map import cpu_kernels
from ngm_service.map.anchoring import Anchors
from ngm_service.map.config import MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.instantiation import add_planned_fields, plan_fields
from ngm_service.map.neighbours import FieldIndex
from ngm_service.map.prior_fusion import fuse_into_bank
from ngm_service.map.prior_upkeep import StoredView, refuse_slot, stale_slots
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh import MeshCache, extract_mesh_steps
from ngm_service.queries.render import render_view
from ngm_service.queries.sdf import query_sdf
from ngm_service.queries.visibility import seen_mask
from ngm_service.storage.capped_store import build_keyframe_store
from ngm_service.storage.config import StorageConfig
from ngm_service.training.config import TrainingConfig
from ngm_service.training.trainer import Trainer, WriteGuard, observed_fields


@dataclass(frozen=True)
class IngestResult:
    """Outcome of ``add_keyframe``."""

    keyframe_id: int
    fields_added: tuple[int, ...]
    duplicate: bool


@dataclass(frozen=True)
class GraphResult:
    """Outcome of ``apply_graph_update`` (``apply_s``: wall time of the update)."""

    seq: int
    fields_moved: tuple[int, ...]
    duplicate: bool
    apply_s: float = 0.0


class Mapper:
    """The neural graph map and everything that reads or writes it.

    Args:
        map_cfg: Field bank / anchoring settings.
        training_cfg: Training step settings.
        query_cfg: Query settings.
        storage_cfg: Keyframe store settings (None = defaults).
        device: Device of the fields.
        seed: Seed of the bank initialisation and the instantiation grid shifts.
    """

    def __init__(
        self,
        map_cfg: MapConfig,
        training_cfg: TrainingConfig,
        query_cfg: QueryConfig,
        storage_cfg: StorageConfig | None = None,
        device: torch.device | str = "cpu",
        seed: int = 0,
    ) -> None:
        self.map_cfg, self.training_cfg, self.query_cfg = map_cfg, training_cfg, query_cfg
        self.storage_cfg = storage_cfg or StorageConfig()
        self.device = torch.device(device)
        self.seed = int(seed)
        self.write_guard: WriteGuard | None = None
        """Held while a training step writes the bank (set by an engine whose queries run on
        another thread; the rest of the mapper's writers run under the engine's lock)."""
        self._warm_lock = threading.Lock()
        self.reset()
        if self._uses_cpu_kernels():
            # before any query (one path per process): ~2.5 s from numba's cache, ~15 s the
            # first time after an install
            cpu_kernels.prepare()

    @classmethod
    def from_settings(cls, settings: Any, device: torch.device | str | None = None) -> Mapper:
        """Build from ``NgmSettings`` (device: the chosen one, default the settings' or CPU)."""
        dev = (
            device
            if device is not None
            else ("cpu" if settings.device == "auto" else settings.device)
        )
        return cls(
            settings.map, settings.training, settings.queries, settings.storage, dev, settings.seed
        )

    def reset(self) -> None:
        """Forget every keyframe and field (a fresh, empty map)."""
        self.bank = FieldBank(self.map_cfg, self.device, seed=self.seed)
        self.anchors = Anchors(self.bank, self.map_cfg.parent_rule)
        if hasattr(self, "store"):
            self.store.close()  # its spill files, if any
        self.store = build_keyframe_store(self.storage_cfg, device="cpu")
        self.trainer = Trainer(self.bank, self.map_cfg, self.training_cfg, self.device)
        self.index = FieldIndex(self.bank, kernels=self.query_cfg.cpu_kernels)
        self.mesh_cache = MeshCache()
        self._rng = np.random.default_rng(self.seed)
        self._observed = torch.zeros(0, dtype=torch.long)
        self._last_camera: tuple[Intrinsics, np.ndarray] | None = None
        self.map_version = 0
        self.last_graph_seq: int | None = None
        self.iterations = 0
        self._prior_stale: dict[int, None] = {}  # an ordered set of slots
        self._warm = False

    def _uses_cpu_kernels(self) -> bool:
        return self.query_cfg.cpu_kernels and self.device.type == "cpu"

    def warm_up_queries(self, wait: bool = False) -> float:
        """Compile (once) the bank's torch inference for its query shapes (no-op with compile
        off; the numba CPU kernels of ``queries.cpu_kernels`` were loaded at construction).

        The torch path runs eager for a shape until its compile is ready. The worker calls
        this at start and every query before it runs (the compiles run in background threads);
        ``wait=True`` blocks until compiled (benchmarks). Returns the seconds it took.
        """
        with self._warm_lock:  # the worker and the query thread
            if self._warm:
                return 0.0
            t0 = time.perf_counter()
            if self.map_cfg.encoding.compile != "off":
                self.bank.warm_up_pairs(wait=wait)
            self._warm = True
            return time.perf_counter() - t0

    def warm_up_training(self) -> None:
        """Start the background compiles of the training step now (see ``Trainer.warm_up``)."""
        self.trainer.warm_up()

    @property
    def warming(self) -> bool:
        """True while background compiles of training or query kernels are running: the
        service works meanwhile, eager and slower, and reports itself not ready yet."""
        return self.trainer.compiling()

    # ------------------------------------------------------------------ ingest
    def add_keyframe(self, kf: Keyframe) -> IngestResult:
        """Store a keyframe, create the fields it needs, and make it the current frame."""
        kid = int(kf.keyframe_id)
        if kid in self.store:
            return IngestResult(kid, (), True)
        # The heavy parts only read the map and run outside the write guard, so that queries
        # on another thread wait only for the short changes.
        T_W_C = np.asarray(kf.T_W_C, np.float64)
        depth = np.asarray(kf.depth_m, np.float32)
        it = kf.intrinsics
        intr = torch.tensor([it.fx, it.fy, it.cx, it.cy], dtype=torch.float64)
        points_W = backproject_depth(
            torch.from_numpy(depth),
            intr,
            torch.from_numpy(T_W_C),
            self.map_cfg.min_depth_m,
            self.map_cfg.max_depth_m,
            self.map_cfg.instantiation_stride,
        )
        seen = self.anchors.observed_by(T_W_C, depth, it)  # existing fields it observes
        centers = plan_fields(self.bank, points_W, self._rng)
        with self._guard():
            self.store.add(kf)
            self.anchors.add_keyframe(kid, T_W_C)
            self.anchors.observe(kid, seen)  # closest rule: adopt the fields it is closer to
            new_ids = add_planned_fields(self.bank, self.anchors, kid, centers)
            self.trainer.on_fields_added(new_ids)
        observed = observed_fields(self.bank, T_W_C, depth, it).cpu()
        with self._guard():
            self._observed = observed
            fused = fuse_into_bank(self.bank, kid, T_W_C, it, depth, kf.rgb)
            self.mesh_cache.mark_dirty(np.concatenate([new_ids.cpu().numpy(), observed, fused]))
            self._last_camera = (it, depth)
            self.map_version += 1
        return IngestResult(kid, tuple(int(i) for i in new_ids.tolist()), False)

    def apply_graph_update(self, upd: GraphUpdate) -> GraphResult:
        """Move keyframes (and their fields) to the corrected poses; remove deleted keyframes."""
        seq = int(upd.seq)
        if self.last_graph_seq is not None and seq <= self.last_graph_seq:
            return GraphResult(seq, (), True)
        t0 = time.perf_counter()
        known = set(self.store.ids())
        poses = {int(k): T for k, T in upd.poses_W_C.items() if int(k) in known}
        removed = {int(k) for k in upd.removed if int(k) in known}
        moved = self.anchors.apply_graph_update(poses, sorted(removed))
        for k, T in poses.items():
            if k not in removed:
                self.store.set_pose(k, T)
        for k in removed:
            self.store.remove(k)
        moved_ids = moved.cpu().tolist()
        self._mark_prior_stale(removed)
        self.mesh_cache.dirty.update(moved_ids)
        self.last_graph_seq = seq
        self.map_version += 1
        return GraphResult(seq, tuple(moved_ids), False, time.perf_counter() - t0)

    def _mark_prior_stale(self, removed: set[int]) -> None:
        """Queue the fields whose prior holds data that no longer fits the graph (moved
        relative to the field, or from a removed keyframe) for re-fusion."""
        prior = self.bank.prior
        if prior is None:
            return
        stale = [s for k in removed for s in prior.forget_keyframe(k)]
        poses = {k: self.anchors.keyframe_pose(k) for k in self.anchors.keyframe_ids()}
        stale += stale_slots(prior, self.bank.T_W_F, poses, self.map_cfg.prior.refuse_tolerance_m)
        self._prior_stale.update(dict.fromkeys(stale))

    @property
    def prior_stale(self) -> int:
        """Fields whose prior waits to be fused again (:meth:`maintain_prior`)."""
        return len(self._prior_stale)

    def maintain_prior(self, max_fields: int = 1) -> int:
        """Fuse up to ``max_fields`` stale fields again from their contributors at the current
        poses (``map.prior_upkeep``); returns how many were fused."""
        done = 0
        while self._prior_stale and done < max_fields:
            slot = next(iter(self._prior_stale))
            del self._prior_stale[slot]
            if not bool(self.bank.alive[slot]):
                continue
            cfg = self.map_cfg
            with self._guard():
                refuse_slot(
                    self.bank.prior, slot, self.bank.T_W_F, self._stored_view,
                    self.bank.truncation_m, (cfg.min_depth_m, cfg.max_depth_m),
                )  # fmt: skip
                self.mesh_cache.mark_dirty([slot])
                self.map_version += 1
            done += 1
        return done

    def _stored_view(self, keyframe_id: int) -> StoredView | None:
        """A stored keyframe at its current pose, for re-fusion (None once removed)."""
        if keyframe_id not in self.store:
            return None
        slot = torch.tensor([self.store.slot(keyframe_id)])
        fx, fy, cx, cy = (float(v) for v in self.store.intrinsics(slot)[0])
        H, W = self.store.image_hw
        return StoredView(
            self.store.pose(keyframe_id),
            Intrinsics(fx, fy, cx, cy, W, H),
            self.store.depth_image(keyframe_id),
            self.store.rgb_image(keyframe_id),
        )

    def set_frame_pose(self, T_W_C: np.ndarray, timestamp_s: float) -> None:
        """Tracking pose of the current frame: fields in its view are sampled preferentially.

        Without the frame's depth, the last keyframe's depth image is used at the new pose.
        """
        del timestamp_s
        T_W_C = np.asarray(T_W_C, np.float64)
        if self._last_camera is None or T_W_C.shape != (4, 4) or not np.isfinite(T_W_C).all():
            return  # nothing to relate it to, or tracking lost
        it, depth = self._last_camera
        self._observed = observed_fields(self.bank, np.asarray(T_W_C, np.float64), depth, it).cpu()

    @property
    def observed_field_ids(self) -> torch.Tensor:
        """Fields seen in the current frame (what the trainer samples preferentially)."""
        return self._observed

    def _guard(self) -> AbstractContextManager:
        return self.write_guard() if self.write_guard is not None else nullcontext()

    # ---------------------------------------------------------------- training
    def train_step(self) -> StepReport:
        """One training step over the stored keyframes."""
        if len(self.store) == 0:
            return StepReport(touched_field_ids=())
        self.store.read_back_step()  # spilled keyframes take turns (none without a RAM cap)
        report = self.trainer.step(
            self.store, self._observed.to(self.bank.device), guard=self.write_guard
        )
        self.iterations += 1
        if report.touched_field_ids:
            self.mesh_cache.mark_dirty(report.touched_field_ids)
            self.map_version += 1
        return report

    # ----------------------------------------------------------------- queries
    def sdf(
        self, p_W: np.ndarray, *, with_grad: bool = False, with_color: bool = False
    ) -> SdfResult:
        """Blended SDF (metres), observed mask, optional gradient and colour at points.

        Raises:
            InvalidInput: ``p_W`` is not ``[N, 3]`` or holds NaN or infinite coordinates.
        """
        pts = np.asarray(p_W)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise InvalidInput(f"p_W: expected [N, 3] points, got shape {list(pts.shape)}")
        if not np.isfinite(pts).all():
            raise InvalidInput("p_W: holds NaN or infinite coordinates")
        self.warm_up_queries()
        return query_sdf(
            self.bank, self.index, p_W, self.query_cfg, with_grad=with_grad, with_color=with_color
        )

    def mesh(self, voxel_size_m: float | None = None, bounds: Any = None) -> MeshResult:
        """Mesh of the map (block cache reused between calls)."""
        steps = self.mesh_steps(voxel_size_m, bounds)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                return done.value

    def mesh_steps(
        self, voxel_size_m: float | None = None, bounds: Any = None
    ) -> Generator[None, None, MeshResult]:
        """:meth:`mesh` in block batches: yields between batches, returns the ``MeshResult``."""
        self.warm_up_queries()
        box = None if bounds is None else np.asarray(bounds, np.float64).reshape(2, 3)
        return extract_mesh_steps(
            self.bank,
            self.query_cfg,
            voxel_size_m=voxel_size_m,
            bounds=box,
            cache=self.mesh_cache,
            # with the prior, coverage already marks unobserved space (no surface there)
            seen_fn=self._seen
            if self.query_cfg.mesh_cull_unseen and self.bank.prior is None
            else None,
        )

    def _seen(self, p_W: torch.Tensor, margin_m: float) -> torch.Tensor:
        """bool [N]: some stored keyframe (current pose) saw the point (see queries.visibility)."""
        slots = self.store.all_slots()  # spilled keyframes too: they saw the older parts
        return seen_mask(
            p_W,
            self.store.poses_W_C(slots),
            self.store.intrinsics(slots),
            self.store.image_hw,
            lambda k, v, u: self.store.depth_at(slots[k], v, u),
            margin_m,
        )

    def render(self, T_W_C: np.ndarray, intrinsics: Intrinsics) -> RenderResult:
        """RGB, depth and normals of the map seen from a camera."""
        self.warm_up_queries()
        return render_view(
            self.bank,
            self.index,
            self.query_cfg,
            T_W_C,
            intrinsics,
            geometry_factor=self.map_cfg.geometry_factor,
            with_normals=True,
        )

    def status(self) -> MapStatus:
        """Counters for status replies."""
        kf = self.store.stats()
        steps = self.bank.iterations[self.bank.alive_ids()].cpu().numpy()
        return MapStatus(
            keyframes=len(self.store),
            fields=int(self.bank.alive.sum()),
            iterations=self.iterations,
            map_version=self.map_version,
            last_graph_seq=self.last_graph_seq,
            field_bank_mb=self.bank.memory_mb(),
            keyframe_store_mb=self.store.memory_mb(),
            keyframes_in_ram=kf.keyframes_in_ram,
            keyframes_spilled=kf.keyframes_spilled,
            keyframe_spill_mb=kf.spill_mb,
            field_steps_min=int(steps.min()) if len(steps) else 0,
            field_steps_median=float(np.median(steps)) if len(steps) else 0.0,
        )

    def keyframe_ids(self) -> list[int]:
        """Ids of the stored keyframes (ascending)."""
        return self.store.ids()

    # ------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the map (checkpoints)."""
        return {
            "bank": self.bank.state_dict(),
            "anchors": _numpy_to_tensors(self.anchors.state_dict()),
            "store": self.store.state_dict(),
            "trainer": self.trainer.state_dict(),
            "counters": {
                "map_version": self.map_version,
                "last_graph_seq": self.last_graph_seq,
                "iterations": self.iterations,
            },
            "rng": self._rng.bit_generator.state,
            # which fields the current frame sees steers training: without it, the steps after
            # a restart would differ from those without one
            "observed": self._observed.cpu().clone(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from :meth:`state_dict` (same settings)."""
        self.reset()
        self.bank.load_state_dict(state["bank"])
        self.anchors.load_state_dict(state["anchors"])
        self.store.load_state_dict(state["store"])
        self.trainer.load_state_dict(state["trainer"])
        counters = state["counters"]
        self.map_version = int(counters["map_version"])
        self.last_graph_seq = counters["last_graph_seq"]
        self.iterations = int(counters["iterations"])
        self._rng.bit_generator.state = state["rng"]
        self._observed = state.get("observed", torch.zeros(0, dtype=torch.long)).long()
        self.index = FieldIndex(self.bank, kernels=self.query_cfg.cpu_kernels)


def _numpy_to_tensors(state: Any) -> Any:
    """numpy arrays (at any depth) as tensors: checkpoints load with ``weights_only=True``,
    which refuses pickled numpy arrays (``Anchors.load_state_dict`` takes either)."""
    if isinstance(state, np.ndarray):
        return torch.from_numpy(state.copy())
    if isinstance(state, dict):
        return {k: _numpy_to_tensors(v) for k, v in state.items()}
    return state
