"""``IngestLedger``: which keyframe ids and graph seqs a map has accepted, and which are in
flight, so that a resend is acknowledged as a duplicate instead of being logged twice.

The engine holds its lock around every call; the ledger itself is not thread-safe.
"""

from __future__ import annotations

from concurrent.futures import Future
from typing import Any

from ngm_service.core.errors import UnknownKeyframe
from ngm_service.core.types import GraphUpdate

Key = tuple[str, int]
"""``("keyframe", id)`` or ``("graph", seq)`` (``commands.ingest_key``)."""


class IngestLedger:
    """Accepted and in-flight ingest keys of one map."""

    def __init__(self) -> None:
        self.in_flight: dict[Key, Future[Any]] = {}
        self._accepted: set[Key] = set()
        self._graph_seq: int | None = None  # newest graph seq accepted or applied

    def is_accepted(self, key: Key) -> bool:
        """Whether ``key`` was accepted (stored, or queued with ``ack="accepted"``)."""
        return key in self._accepted

    def is_stale_graph(self, key: Key) -> bool:
        """A graph seq not newer than one accepted: applying it would move the map back."""
        return key[0] == "graph" and self._graph_seq is not None and key[1] <= self._graph_seq

    def mark(self, key: Key) -> None:
        """Record ``key`` as accepted (a later resend is a duplicate)."""
        self._accepted.add(key)
        if key[0] == "graph":
            self._graph_seq = max(key[1], -1 if self._graph_seq is None else self._graph_seq)

    def track(self, key: Key, fut: Future[Any], lock: Any) -> None:
        """Hold ``fut`` as the in-flight command of ``key`` until it is done; a success marks
        ``key`` accepted. ``lock`` is the engine's, taken by the done-callback."""
        self.in_flight[key] = fut

        def settle(done: Future[Any]) -> None:
            with lock:
                self.in_flight.pop(key, None)
                if not done.cancelled() and done.exception() is None:
                    self.mark(key)  # stored: a resend is a duplicate, never logged twice

        fut.add_done_callback(settle)

    def reset(self) -> None:
        """Forget what was accepted (the map was reset); in-flight commands stay tracked."""
        self._accepted.clear()
        self._graph_seq = None

    def check_known(self, upd: GraphUpdate) -> None:
        """Refuse an update naming keyframes neither stored nor queued; ingest is FIFO, so a
        queued keyframe is stored before the update is applied.

        Raises:
            UnknownKeyframe: Names the unknown ids; nothing is logged or applied and the seq
                stays free.
        """
        for name, ids in (("poses", upd.poses_W_C), ("removed", upd.removed)):
            unknown = sorted(
                k
                for k in {int(k) for k in ids}
                if ("keyframe", k) not in self._accepted and ("keyframe", k) not in self.in_flight
            )
            if unknown:
                shown = ", ".join(map(str, unknown[:5]))
                more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
                raise UnknownKeyframe(
                    f"{name}: keyframes {shown}{more} were never received by this map; graph "
                    f"update seq {upd.seq} is refused (nothing applied; send the keyframes first)"
                )
