"""The engine: one worker thread that owns the device and the map; commands return futures.

Nothing here imports torch at import time (``config.py`` composes ``engine.config``).
"""

from ngm_service.engine.commands import (
    ApplyGraphUpdate,
    Command,
    EngineEvent,
    EngineStatus,
    ExtractMesh,
    GetStatus,
    IngestKeyframe,
    Lane,
    MapperLike,
    QuerySdf,
    QueueDepths,
    RenderView,
    ResetMap,
    SaveMap,
    SetFramePose,
)
from ngm_service.engine.engine import MappingEngine

__all__ = [
    "ApplyGraphUpdate",
    "Command",
    "EngineEvent",
    "EngineStatus",
    "ExtractMesh",
    "GetStatus",
    "IngestKeyframe",
    "Lane",
    "MapperLike",
    "MappingEngine",
    "QuerySdf",
    "QueueDepths",
    "RenderView",
    "ResetMap",
    "SaveMap",
    "SetFramePose",
]
