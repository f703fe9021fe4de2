"""Start-up: rebuild the map from the data dir (newest valid checkpoint + the log after it)."""

from __future__ import annotations

import logging
from typing import Any

from ngm_service.engine.journal import Journal
from ngm_service.engine.ledger import IngestLedger

logger = logging.getLogger(__name__)


def restore_map(journal: Journal, mapper: Any, ledger: IngestLedger) -> int:
    """Load the newest valid checkpoint into ``mapper`` and apply the log records after it.

    A damaged newest checkpoint is skipped with a warning naming the file, and the previous
    one plus a longer log tail is used (``storage.recovery``). Every keyframe id and graph seq
    restored is marked in ``ledger`` so that resends are acknowledged as duplicates.

    Args:
        journal: The data dir's log (None inside: checkpoints only) and settings hash.
        mapper: The (empty) map to fill.
        ledger: The engine's ingest ledger.

    Returns:
        How many logged records were replayed after the checkpoint.
    """
    data_dir, wal, config_hash = journal.data_dir, journal.wal, journal.config_hash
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


def recover_worker(journal: Journal | None, worker: Any, admission: Any) -> int:
    """``MappingEngine.recover``: restore the worker's map from the data dir (nothing without
    one), seed the admission's image size from it and let training start.

    Returns:
        How many logged keyframes and graph updates were replayed after the checkpoint.
    """
    if journal is None:
        return 0
    mapper = worker.mapper
    try:
        replayed = restore_map(journal, mapper, admission.ledger)
    finally:
        admission.image_size.seed(mapper)
    if mapper.keyframe_ids():
        worker.mark_has_data()
    worker.version = mapper.map_version
    return replayed
