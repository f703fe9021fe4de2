"""Settings of the keyframe store, checkpoints and write-ahead log."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field


class StorageConfig(BaseModel):
    """Where and how keyframes and the map are kept."""

    model_config = ConfigDict(frozen=True, extra="forbid", use_attribute_docstrings=True)

    data_dir: Path | None = None
    """Directory for the write-ahead log and checkpoints; None keeps everything in memory."""
    depth_format: Literal["float16", "uint16"] = "float16"
    """In-memory depth encoding of stored keyframes."""
    max_keyframes_in_ram: int | None = Field(None, ge=1)
    """Cap of keyframes held in RAM; older ones spill to the data dir (None = no cap)."""
    checkpoint_interval_s: float = Field(300.0, gt=0)
    """Seconds between periodic checkpoints when a data dir is set."""
    checkpoints_kept: int = Field(3, ge=1)
    """Newest checkpoints kept in the data dir (older ones are deleted after each save)."""
    wal_segment_max_bytes: int = Field(64 << 20, ge=1 << 20)
    """Size at which the write-ahead log starts a new segment file."""
    wal_compaction: bool = False
    """Delete log segments that every kept checkpoint covers; only safe once checkpoints (or
    the keyframe store) hold the keyframes' images, which the log otherwise archives."""
