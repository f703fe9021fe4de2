"""``NgmClient``'s subscriptions: map events and the service's liveliness.

Both callbacks run on Zenoh threads; an exception in one is logged, never raised into Zenoh.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import zenoh

from ngm_client import _transport as zt
from ngm_schemas import MapEvent, MapKeys, decode

logger = logging.getLogger(__name__)


class WatchCalls:
    """The subscription half of ``NgmClient`` (it provides ``session`` and ``keys``)."""

    session: zenoh.Session
    keys: MapKeys

    def subscribe_events(self, callback: Callable[[MapEvent], None]) -> Any:
        """Call ``callback(MapEvent)`` for every map change; undeclare the returned subscriber.

        Example:
            >>> sub = ngm.subscribe_events(lambda ev: print(ev.map_version))  # doctest: +SKIP
        """

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                callback(decode(sample.payload.to_bytes(), MapEvent))
            except Exception:  # a viewer's bug must not kill the zenoh callback thread
                logger.exception("map event callback failed")

        return self.session.declare_subscriber(self.keys.events, on_sample)

    def watch_service(self, callback: Callable[[bool], None]) -> Any:
        """Call ``callback(up)`` with the service's state now, then each time it changes.

        The state is the service's liveliness token (``ngm/<m>/alive``): ``True`` while it is
        declared; ``False`` when the service stops or dies (a SIGKILLed service is reported
        within milliseconds) or when this client loses its router; ``True`` again when it is
        back (a restarted service, a reconnected router, a healed link). Repeated reports of
        the same state are dropped. A frozen link is only noticed after the Zenoh lease
        (about 10 s). The first call, with the state now (a liveliness query, at most 1 s),
        is made before this returns, on the caller's thread; later ones run on a Zenoh
        thread: keep the callback short, do not call the service from it. Watch once per
        client and keep the handle: a second watcher declared on the same session within
        about a second after the service stopped was seen to get a stale "up" from Zenoh's
        liveliness history (eclipse-zenoh 1.10.2), never followed by "gone".

        Args:
            callback: Called with True (up) or False (gone).

        Returns:
            A handle; ``undeclare()`` it to stop watching.

        Example:
            >>> w = ngm.watch_service(lambda up: print("up" if up else "gone"))  # doctest: +SKIP
            up
            >>> w.undeclare()   # doctest: +SKIP
        """
        return zt.watch_liveliness(self.session, self.keys.alive, callback)
