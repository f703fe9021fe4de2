"""How the mapper's map changes from ingest: keyframes, graph updates, frame poses, and the
re-fusion of the priors a graph update left stale.

Ingest is idempotent: keyframes are deduplicated by id and graph updates by ``seq`` (see
``engine.mapper``).
"""

from __future__ import annotations

import logging
import time
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass

import numpy as np
import torch

from ngm_service.core.geometry import backproject_depth
from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe
from ngm_service.map.instantiation import add_planned_fields, plan_fields
from ngm_service.map.prior_fusion import fuse_into_bank
from ngm_service.map.prior_upkeep import StoredView, refuse_slots, stale_slots
from ngm_service.training.trainer import observed_fields

logger = logging.getLogger(__name__)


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


class MapIngest:
    """Ingest; mixed into ``engine.mapper.Mapper``, whose ``__init__`` and ``reset`` set the
    state these methods use."""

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
            boxes: list[np.ndarray] = []
            fused = fuse_into_bank(self.bank, kid, T_W_C, it, depth, kf.rgb, boxes)
            if self.bank.prior is not None:  # the mesh changes where the priors did
                self.mesh_cache.mark_dirty(new_ids.cpu().numpy())
                self.mesh_cache.mark_boxes(np.concatenate([np.zeros((0, 2, 3)), *boxes]))
            else:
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
        if stale:
            pairs = sum(len(prior.contributors.get(s, ())) for s in set(stale))
            logger.info(
                "graph update: %d fields' priors to fuse again (%d keyframe fusions), %d waiting",
                len(set(stale)), pairs, len(self._prior_stale),
            )  # fmt: skip

    @property
    def prior_stale(self) -> int:
        """Fields whose prior waits to be fused again (:meth:`maintain_prior`)."""
        return len(self._prior_stale)

    def maintain_prior(self, max_fields: int = 1) -> int:
        """Fuse up to ``max_fields`` stale fields again, together, from their contributors at
        the current poses (``map.prior_upkeep.refuse_slots``: each keyframe read once for all
        of them); returns how many were fused."""
        batch = []
        while self._prior_stale and len(batch) < max_fields:
            slot = next(iter(self._prior_stale))
            del self._prior_stale[slot]
            if bool(self.bank.alive[slot]):
                batch.append(slot)
        if not batch:
            return 0
        cfg = self.map_cfg
        with self._guard():
            refuse_slots(
                self.bank.prior, batch, self.bank.T_W_F, self._stored_view,
                self.bank.truncation_m, (cfg.min_depth_m, cfg.max_depth_m),
            )  # fmt: skip
            self.mesh_cache.mark_dirty(batch)
            self.map_version += 1
        return len(batch)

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
