"""Dataset readers, synthetic scenes, a ray caster and a SLAM simulator (torch-free leaf).

Importing this package is cheap: every name below is imported on first use.

    >>> from ngm_service.datasets import open_dataset
    >>> ds = open_dataset("synthetic:room?seed=0&frames=50")  # doctest: +SKIP
    >>> frame = ds[0]                                         # doctest: +SKIP
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "Intrinsics": "types",
    "Frame": "types",
    "Dataset": "base",
    "SequenceDataset": "base",
    "open_dataset": "spec",
    "parse_spec": "spec",
    "RayCaster": "raycast",
    "ReplicaDataset": "replica",
    "TumDataset": "tum",
    "RedwoodDataset": "redwood",
    "OrbSlamDataset": "orbslam",
    "OrbSlamRecording": "orbslam",
    "SyntheticDataset": "synthetic",
    "FrameEvent": "events",
    "KeyframeEvent": "events",
    "GraphUpdateEvent": "events",
    "Timeline": "events",
    "SlamSimConfig": "slam_sim",
    "simulate_slam": "slam_sim",
}

__all__ = [
    "Dataset",
    "Frame",
    "FrameEvent",
    "GraphUpdateEvent",
    "Intrinsics",
    "KeyframeEvent",
    "OrbSlamDataset",
    "OrbSlamRecording",
    "RayCaster",
    "RedwoodDataset",
    "ReplicaDataset",
    "SequenceDataset",
    "SlamSimConfig",
    "SyntheticDataset",
    "Timeline",
    "TumDataset",
    "open_dataset",
    "parse_spec",
    "simulate_slam",
]

if TYPE_CHECKING:  # pragma: no cover
    from ngm_service.datasets.base import Dataset, SequenceDataset
    from ngm_service.datasets.events import FrameEvent, GraphUpdateEvent, KeyframeEvent, Timeline
    from ngm_service.datasets.orbslam import OrbSlamDataset, OrbSlamRecording
    from ngm_service.datasets.raycast import RayCaster
    from ngm_service.datasets.redwood import RedwoodDataset
    from ngm_service.datasets.replica import ReplicaDataset
    from ngm_service.datasets.slam_sim import SlamSimConfig, simulate_slam
    from ngm_service.datasets.spec import open_dataset, parse_spec
    from ngm_service.datasets.synthetic import SyntheticDataset
    from ngm_service.datasets.tum import TumDataset
    from ngm_service.datasets.types import Frame, Intrinsics


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
