"""``NgmClient``'s readiness calls: wait until the service is up, or until it is at full speed.

A service is *ready* from the moment it accepts keyframes and answers queries. On a first
start (or with a new kernel cache) it is also *warming* for a while: its kernels compile in the
background and it is slower until they are in (``StatusReply.warming``). Front-ends never wait
for that: keyframes sent meanwhile are acknowledged and stored like any other.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable

import zenoh

from ngm_client import _transport as zt
from ngm_client.errors import NgmError, NgmUnavailable
from ngm_schemas import MapKeys, StatusReply

logger = logging.getLogger(__name__)


def warming_note(status: StatusReply) -> str:
    """One line that says a service is warming up, what compiles and for how long.

    Example:
        >>> warming_note(status)   # doctest: +SKIP
        'the service is warming up (compiling numba query kernels, about 12 s left): ...'
    """
    what = ", ".join(status.warming_kernels) or "kernels"
    left = (
        f"about {status.warming_s_left:.0f} s left"
        if status.warming_s_left is not None
        else "time left not known yet (first start with this cache)"
    )
    return (
        f"the service is warming up (compiling {what}; {left}): it stores keyframes and "
        "answers queries now, slower until then"
    )


class ReadinessCalls:
    """The readiness half of ``NgmClient`` (it provides ``session``, ``keys``, ``status``)."""

    session: zenoh.Session
    keys: MapKeys
    status: Callable[..., StatusReply]

    def wait_until_ready(
        self,
        timeout_s: float = 30.0,
        poll_s: float = 0.1,
        on_warming: Callable[[StatusReply], None] | None = None,
    ) -> StatusReply:
        """Block until the service's liveliness token is up and it answers status as ready
        (accepting keyframes and answering queries; it may still be warming up).

        Args:
            timeout_s: Longest wait.
            poll_s: Delay between two attempts.
            on_warming: Called once with the status when the ready service is still warming
                (default: one INFO log line, :func:`warming_note`).

        Returns:
            The first ready status.

        Raises:
            NgmUnavailable: The service did not become ready in time.

        Example:
            >>> status = ngm.wait_until_ready(timeout_s=60)   # doctest: +SKIP
            >>> status.device
            'cpu'
        """
        status = self._poll_ready(timeout_s, poll_s)
        if status.warming:
            if on_warming is None:
                logger.info("%s: %s", self.keys.prefix, warming_note(status))
            else:
                on_warming(status)
        return status

    def wait_until_warm(self, timeout_s: float = 600.0, poll_s: float = 0.5) -> StatusReply:
        """Block until the service is at full speed (ready and no longer warming), at most
        ``timeout_s``; never refuses a service that is still warming then.

        Benchmarks use it so that what they time is the service at full speed.

        Returns:
            The last status: ``warming`` false, or still true after ``timeout_s``.

        Raises:
            NgmUnavailable: The service was not even ready within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        status = self._poll_ready(timeout_s, poll_s)
        while status.warming and time.monotonic() < deadline:
            time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))
            try:
                status = self.status(timeout_s=max(0.1, min(5.0, deadline - time.monotonic())))
            except NgmError:
                continue  # a status lost in a busy moment: the next one will do
        return status

    def _poll_ready(self, timeout_s: float, poll_s: float) -> StatusReply:
        deadline = time.monotonic() + timeout_s
        last = "no liveliness token"
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise NgmUnavailable(
                    f"{self.keys.prefix}: not ready after {timeout_s:.3g} s ({last})"
                )
            if zt.liveliness_present(self.session, self.keys.alive, min(1.0, remaining)):
                try:
                    status = self.status(timeout_s=max(0.1, min(5.0, remaining)))
                    if status.ready:
                        return status
                    last = "service not ready"
                except NgmError as exc:
                    last = str(exc)
            time.sleep(min(poll_s, max(0.0, deadline - time.monotonic())))
