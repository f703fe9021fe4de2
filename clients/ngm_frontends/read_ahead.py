"""Load a few events ahead of the sender, in a thread of their own.

A dataset's keyframe images are read or rendered on demand (a synthetic frame is ray cast:
tens of milliseconds to a second for the first one, which also loads the scene). A front-end
that starts reading when it starts sending waits for that before its first keyframe, and again
between keyframes; :class:`ReadAhead` reads while the service starts and while acks travel.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterable, Iterator
from typing import Any

_END = object()


class ReadAhead:
    """Iterate ``events`` with up to ``depth`` of them loaded ahead by a daemon thread.

    Iterate it once. An exception of the loader is raised where the consumer reaches it.

    Args:
        events: A sized iterable (e.g. ``datasets.Timeline``).
        depth: Events held ready at most (bounds the memory of loaded images).

    Example:
        >>> events = ReadAhead(timeline).start()   # doctest: +SKIP
        >>> for event in events: ...               # doctest: +SKIP
    """

    def __init__(self, events: Iterable[Any], depth: int = 4) -> None:
        if depth < 1:
            raise ValueError(f"depth must be at least 1, got {depth}")
        self._events = events
        self._queue: queue.Queue[Any] = queue.Queue(depth)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    def __len__(self) -> int:
        return len(self._events)  # type: ignore[arg-type]

    def start(self) -> ReadAhead:
        """Start loading now (iterating starts it too)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._load, name="ngm-read-ahead", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop loading (the consumer left early)."""
        self._stop.set()

    def _put(self, item: Any) -> bool:
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.2)
                return True
            except queue.Full:
                continue
        return False

    def _load(self) -> None:
        try:
            for event in self._events:
                if not self._put(event):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            self._put(_Failed(exc))
            return
        self._put(_END)

    def __iter__(self) -> Iterator[Any]:
        self.start()
        try:
            while True:
                item = self._queue.get()
                if item is _END:
                    return
                if isinstance(item, _Failed):
                    raise item.exc
                yield item
        finally:
            self.close()


class _Failed:
    def __init__(self, exc: BaseException) -> None:
        self.exc = exc
