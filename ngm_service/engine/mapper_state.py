"""What the mapper reports and how it is saved and restored: status counters, the stored
keyframe ids, and its state dict (checkpoints).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from ngm_service.core.types import MapStatus
from ngm_service.map.neighbours import FieldIndex


class MapState:
    """Status and state; mixed into ``engine.mapper.Mapper``, whose ``__init__`` and ``reset``
    set the state these methods use."""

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
