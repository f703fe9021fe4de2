"""Start-up: rebuild the map from the data dir (newest valid checkpoint + the log after it)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from ngm_service.engine.ledger import IngestLedger

logger = logging.getLogger(__name__)


def restore_map(
    data_dir: Path, mapper: Any, ledger: IngestLedger, *, wal: Any, config_hash: str
) -> int:
    """Load the newest valid checkpoint into ``mapper`` and apply the log records after it.

    A damaged newest checkpoint is skipped with a warning naming the file, and the previous
    one plus a longer log tail is used (``storage.recovery``). Every keyframe id and graph seq
    restored is marked in ``ledger`` so that resends are acknowledged as duplicates.

    Args:
        data_dir: The service's data dir.
        mapper: The (empty) map to fill.
        ledger: The engine's ingest ledger.
        wal: The write-ahead log the engine will append to (None: checkpoints only).
        config_hash: Hash of the current settings (a mismatch is warned about).

    Returns:
        How many logged records were replayed after the checkpoint.
    """
    from ngm_service.storage.recovery import recover

    state = recover(data_dir, wal=wal)
    for warning in state.warnings:
        logger.warning("recovery: %s", warning)
    if state.checkpoint_state is not None and state.meta is not None:
        if state.meta.config_hash != config_hash:
            logger.warning("checkpoint %s was written with other settings", state.meta.sequence)
        mapper.load_state_dict(state.checkpoint_state)
        for kid in mapper.keyframe_ids():  # known to graph updates, resends are duplicates
            ledger.mark(("keyframe", kid))
    for record in state.tail_records:
        if record.kind == "keyframe":
            mapper.add_keyframe(record.value)
            ledger.mark(("keyframe", record.value.keyframe_id))
        else:
            mapper.apply_graph_update(record.value)
            ledger.mark(("graph", record.value.seq))
    seq = mapper.status().last_graph_seq
    if seq is not None:
        ledger.mark(("graph", int(seq)))
    logger.info(
        "recovered %s + %d logged records from %s",
        f"checkpoint {state.meta.sequence}" if state.meta is not None else "no checkpoint",
        len(state.tail_records),
        data_dir,
    )
    return len(state.tail_records)
