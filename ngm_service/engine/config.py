"""Settings of the engine worker: queues, scheduling and training mode."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class EngineConfig(BaseModel):
    """Queue bounds and the training schedule of the one worker that owns the map."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    mode: Literal["continuous", "lockstep"] = "continuous"
    """continuous: train whenever idle; lockstep: N_it steps per keyframe (reproducible)."""
    query_queue_size: int = Field(64, ge=1)
    """Pending queries before BUSY."""
    ingest_queue_size: int = Field(32, ge=1)
    """Pending keyframes / graph updates before BUSY."""
    query_timeout_s: float = Field(10.0, gt=0)
    """Deadline of a query inside the engine."""
    status_interval_s: float = Field(10.0, gt=0)
    """Seconds between the one-line status log messages."""
