"""The paper's mesh evaluation: culling, ICP alignment, accuracy / completion / F1 (torch-free).

Importing this package is cheap; ``evaluate_mesh`` and friends load on first use.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "evaluate_mesh": "metrics",
    "METRIC_KEYS": "metrics",
    "metrics_from_distances": "metrics",
    "cull_mesh": "culling",
    "CullSettings": "culling",
    "icp_point_to_plane": "align",
    "load_mesh": "io",
    "load_trajectory": "io",
    "load_intrinsics": "io",
}

__all__ = [
    "METRIC_KEYS",
    "CullSettings",
    "cull_mesh",
    "evaluate_mesh",
    "icp_point_to_plane",
    "load_intrinsics",
    "load_mesh",
    "load_trajectory",
    "metrics_from_distances",
]

if TYPE_CHECKING:  # pragma: no cover
    from ngm_service.eval.align import icp_point_to_plane
    from ngm_service.eval.culling import CullSettings, cull_mesh
    from ngm_service.eval.io import load_intrinsics, load_mesh, load_trajectory
    from ngm_service.eval.metrics import METRIC_KEYS, evaluate_mesh, metrics_from_distances


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
