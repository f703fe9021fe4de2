"""The service's warm-up: kernels that compile in the background while it already works.

From its start the service stores keyframes, trains and answers queries, eager and on the
torch path; meanwhile numba's query kernels load and torch compiles the training step and the
query encoding in background threads (``core.compiled``, ``map.cpu_kernels``). Status says
``warming`` until they are done, which ones still compile, and how long that should take
(from the last warm-up recorded in the kernel cache, ``core.compile_cache``); once done, one
log line says when the service reached full speed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class WarmUpState:
    """Where the warm-up stands.

    Attributes:
        warming: Kernels still compile (the service works, slower).
        kernels: Their names.
        s_left: Estimated seconds until full speed; None where not known (no earlier warm-up
            recorded, or past the estimate already).
        elapsed_s: Seconds since the start.
    """

    warming: bool
    kernels: tuple[str, ...] = ()
    s_left: float | None = None
    elapsed_s: float = 0.0


class WarmUp:
    """Follows the mapper's background compiles from the engine's start.

    Args:
        mapper: Anything with ``warming_kernels() -> list[str]`` (else never warming).
        max_s: Report full speed at the latest this long after the start (a compile that
            hangs must not keep status warming forever).
        expected_s: How long the last warm-up took (None: unknown).
        on_done: Called once with the seconds to full speed (from the worker thread).
    """

    def __init__(
        self,
        mapper: Any,
        max_s: float,
        expected_s: float | None = None,
        on_done: Callable[[float], None] | None = None,
    ) -> None:
        self._mapper = mapper
        self.max_s = max_s
        self.expected_s = expected_s
        self.on_done = on_done
        self.started_s = time.monotonic()
        self.done_after_s: float | None = None
        """Seconds from the start to full speed, once reached."""

    def state(self) -> WarmUpState:
        """The warm-up now (any thread)."""
        elapsed = time.monotonic() - self.started_s
        if self.done_after_s is not None or elapsed > self.max_s:
            return WarmUpState(False, elapsed_s=elapsed)
        names = getattr(self._mapper, "warming_kernels", None)
        kernels = tuple(names()) if names is not None else ()
        if not kernels:
            return WarmUpState(False, elapsed_s=elapsed)
        left = None if self.expected_s is None else self.expected_s - elapsed
        return WarmUpState(True, kernels, left if left is not None and left > 0 else None, elapsed)

    def poll(self) -> None:
        """Notice the end of the warm-up once: log it and call ``on_done`` (worker thread)."""
        if self.done_after_s is not None:
            return
        st = self.state()
        if st.warming:
            return
        self.done_after_s = st.elapsed_s
        if st.elapsed_s > self.max_s:
            logger.warning(
                "kernels still compiling %.0f s after the start: reporting full speed anyway",
                st.elapsed_s,
            )
            return
        logger.info("at full speed: kernels compiled %.1f s after the start", st.elapsed_s)
        if self.on_done is not None:
            try:
                self.on_done(st.elapsed_s)
            except Exception:  # a record that cannot be written must not stop the worker
                logger.exception("recording the warm-up failed")
