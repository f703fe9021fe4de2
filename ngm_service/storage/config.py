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
    keyframe_ram_mb: float | None = Field(2048.0, gt=0)
    """Cap of the keyframe images held in RAM, MiB (None = no cap; the default 2 GiB holds
    some 1,400 keyframes of 640x480, so a long run cannot grow without bound). Older
    keyframes spill to ``<data_dir>/spill`` (without a data dir: a private temporary
    directory removed at exit) and are read back for training at a reduced rate; read-back
    rows count against the cap."""
    max_keyframes_in_ram: int | None = Field(None, ge=2)
    """Cap of the keyframes with images in RAM, read-back ones included (None = no cap); spills
    like ``keyframe_ram_mb`` (with both set, the smaller cap applies)."""
    read_back_keyframes: int = Field(4, ge=1)
    """Rows of the read-back cache of spilled keyframes (at most half of the capped rows)."""
    spill_reads_per_step: int = Field(1, ge=1)
    """Spilled keyframes read from disk per training step (the rate they are trained at)."""
    checkpoint_interval_s: float = Field(300.0, gt=0)
    """Seconds between periodic checkpoints when a data dir is set."""
    checkpoints_kept: int = Field(3, ge=1)
    """Newest checkpoints kept in the data dir (older ones are deleted after each save)."""
    wal_segment_max_bytes: int = Field(64 << 20, ge=1 << 20)
    """Size at which the write-ahead log starts a new segment file."""
    wal_compaction: bool = True
    """Delete log segments that every kept checkpoint covers (the engine's checkpoints hold
    every keyframe's images, so nothing is lost); False keeps the whole log as an archive."""
