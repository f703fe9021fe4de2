"""Single-threaded composition of the map: bank, anchors, keyframe store, trainer, queries.

The engine worker and ``ngm-bench`` drive a ``Mapper``; nothing here is thread-safe (one owner).
Ingest is idempotent: keyframes are deduplicated by id and graph updates by ``seq`` (an update
whose seq is not newer than the last applied one is reported as a duplicate and ignored).

This module builds the map and holds training and the queries; ``mapper_ingest`` changes the
map from ingest and ``mapper_state`` reports and saves it (both mixed into ``Mapper``).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Generator
from typing import Any

import numpy as np
import torch

from ngm_service.core.errors import InvalidInput
from ngm_service.core.types import Intrinsics, MeshResult, RenderResult, SdfResult, StepReport
from ngm_service.engine.mapper_ingest import GraphResult, IngestResult, MapIngest
from ngm_service.engine.mapper_state import MapState
from ngm_service.map import cpu_kernels
from ngm_service.map.anchoring import Anchors
from ngm_service.map.config import MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.config import QueryConfig
from ngm_service.queries.mesh import MeshCache, extract_mesh_steps
from ngm_service.queries.render import render_view
from ngm_service.queries.sdf import query_sdf
from ngm_service.queries.visibility import seen_mask
from ngm_service.storage.capped_store import build_keyframe_store
from ngm_service.storage.config import StorageConfig
from ngm_service.training.config import TrainingConfig
from ngm_service.training.trainer import Trainer, WriteGuard

__all__ = ["GraphResult", "IngestResult", "Mapper"]  # the results live in mapper_ingest


class Mapper(MapIngest, MapState):
    """The neural graph map and everything that reads or writes it.

    Args:
        map_cfg: Field bank / anchoring settings.
        training_cfg: Training step settings.
        query_cfg: Query settings.
        storage_cfg: Keyframe store settings (None = defaults).
        device: Device of the fields.
        seed: Seed of the bank initialisation and the instantiation grid shifts.
        kernels_in_background: Load the numba CPU kernels in a thread of their own (a service:
            it answers on the torch path meanwhile) instead of before construction returns.
    """

    def __init__(
        self,
        map_cfg: MapConfig,
        training_cfg: TrainingConfig,
        query_cfg: QueryConfig,
        storage_cfg: StorageConfig | None = None,
        device: torch.device | str = "cpu",
        seed: int = 0,
        kernels_in_background: bool = False,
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
            # 0.7-2.5 s from numba's cache, 15-40 s the first time after an install: before
            # any query (one path per process), or beside them in a service
            cpu_kernels.prepare(background=kernels_in_background)

    @classmethod
    def from_settings(
        cls,
        settings: Any,
        device: torch.device | str | None = None,
        kernels_in_background: bool = False,
    ) -> Mapper:
        """Build from ``NgmSettings`` (device: the chosen one, default the settings' or CPU)."""
        dev = (
            device
            if device is not None
            else ("cpu" if settings.device == "auto" else settings.device)
        )
        return cls(
            settings.map,
            settings.training,
            settings.queries,
            settings.storage,
            dev,
            settings.seed,
            kernels_in_background=kernels_in_background,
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

    def warming_kernels(self) -> list[str]:
        """Names of the kernels that compile in the background now (empty: full speed; the
        service works meanwhile, eager and slower: ``engine.warm_up``)."""
        names = []
        if self._uses_cpu_kernels() and cpu_kernels.loading():
            names.append("numba query kernels")
        names += self.trainer.compiling_kernels()
        return names

    # ---------------------------------------------------------------- training
    def train_step(self) -> StepReport:
        """One training step over the stored keyframes."""
        if len(self.store) == 0:
            return StepReport(touched_field_ids=())
        self.store.read_back_step()  # spilled keyframes take turns (none without a RAM cap)
        report = self.trainer.step(self.store, self._observed, guard=self.write_guard)
        self.iterations += 1
        if report.touched_field_ids:
            self.mesh_cache.mark_trained(report.touched_field_ids)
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

    def mesh(
        self,
        voxel_size_m: float | None = None,
        bounds: Any = None,
        since_version: int | None = None,
    ) -> MeshResult:
        """Mesh of the map (block cache reused between calls); ``since_version``: only the
        blocks changed after that map version (``MeshResult.region_blocks``)."""
        steps = self.mesh_steps(voxel_size_m, bounds, since_version=since_version)
        while True:
            try:
                next(steps)
            except StopIteration as done:
                return done.value

    def mesh_steps(
        self,
        voxel_size_m: float | None = None,
        bounds: Any = None,
        *,
        unit_s: float | None = None,
        since_version: int | None = None,
    ) -> Generator[None, None, MeshResult]:
        """:meth:`mesh` in block batches: yields between batches, returns the ``MeshResult``
        (``unit_s``: size the batches to take about that long, see ``extract_mesh_steps``)."""
        self.warm_up_queries()
        box = None if bounds is None else np.asarray(bounds, np.float64).reshape(2, 3)
        return extract_mesh_steps(
            self.bank,
            self.query_cfg,
            voxel_size_m=voxel_size_m,
            bounds=box,
            cache=self.mesh_cache,
            unit_s=unit_s,
            version=self.map_version,
            since_version=since_version,
            # with the prior, coverage already marks unobserved space (no surface there)
            seen_fn=self._seen
            if self.query_cfg.mesh_cull_unseen and self.bank.prior is None
            else None,
        )

    def field_spheres_W(self) -> tuple[np.ndarray, float] | None:
        """float64 ``[F, 3]`` world centres of the alive fields and their radius (None: no
        field): the space a mesh of the whole map searches (the engine's mesh cost bound)."""
        ids = self.bank.alive_ids()
        if ids.numel() == 0:
            return None
        centers = self.bank.centers_W()[ids.to(self.bank.centers_W().device)]
        return centers.detach().double().cpu().numpy().reshape(-1, 3), float(self.bank.radius_m)

    def render_samples_per_ray(self) -> int:
        """Most samples one rendered pixel evaluates (the engine's render cost bound): the
        coarse surface search to the far plane, the depth-guided samples, and the normal's
        gradient (6 evaluations by central differences, about as many by autograd)."""
        q = self.query_cfg
        coarse = math.ceil(q.render_far_m / (q.render_coarse_step_tau * self.map_cfg.truncation_m))
        return coarse + 1 + q.render_depth_samples + 6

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
