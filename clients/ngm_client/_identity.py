"""Which session is the map's service: replies from any other are refused.

Zenoh hands a query to every matching queryable, so anyone on the router who declares
``ngm/<m>/query/sdf`` can answer a planner (false free space). The service declares the
liveliness token ``ngm/<m>/svc/<its session id>``; the client discovers that id once (again
after the service restarted with a new one) and accepts a reply only when Zenoh's
``replier_id`` is that session. With Zenoh access control (docs/deployment.md) nobody else may
declare the token or a queryable; without it, an impostor that joins later is ignored with a
warning, and a second token for the map is refused loudly instead of guessing.
"""

from __future__ import annotations

import logging
import threading

import zenoh

from ngm_client.errors import NgmUnavailable
from ngm_schemas import MapKeys

logger = logging.getLogger(__name__)


class ServiceIdentity:
    """The session id of the map's service, discovered from its liveliness token.

    Args:
        session: The client's session.
        keys: The map's keys.
        pinned: A session id fixed by configuration (no discovery; e.g. a deployment that
            runs the service with a known id).
    """

    def __init__(self, session: zenoh.Session, keys: MapKeys, pinned: str | None = None) -> None:
        self.session = session
        self.keys = keys
        self.pinned = pinned
        self._zid: str | None = pinned
        self._lock = threading.Lock()
        self._warned: set[str] = set()

    def expected(self, timeout_s: float) -> str:
        """The service's session id (discovered now if not known).

        Raises:
            NgmUnavailable: No service token for the map, or more than one (an impostor:
                the message names every id).
        """
        with self._lock:
            if self._zid is None:
                self._zid = self._discover(timeout_s)
            return self._zid

    def forget(self, zid: str) -> None:
        """The service ``zid`` did not answer: discover again next time (it may have
        restarted with a new session id)."""
        with self._lock:
            if self.pinned is None and self._zid == zid:
                self._zid = None

    def refused(self, key: str, replier: str) -> None:
        """Log (once per replier) a reply from a session that is not the service."""
        if replier not in self._warned:
            self._warned.add(replier)
            logger.warning(
                "%s: refused a reply from session %s, which is not the map's service %s "
                "(an impostor on the router?)",
                key,
                replier,
                self._zid,
            )

    def _discover(self, timeout_s: float) -> str:
        try:
            replies = list(self.session.liveliness().get(self.keys.services, timeout=timeout_s))
        except zenoh.ZError as exc:
            raise NgmUnavailable(f"{self.keys.services}: {exc}") from None
        zids = sorted({str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok})
        if not zids:
            raise NgmUnavailable(f"{self.keys.prefix}: no service token ({self.keys.services})")
        if len(zids) > 1:
            raise NgmUnavailable(
                f"{self.keys.prefix}: {len(zids)} sessions claim to be the map's service "
                f"({', '.join(zids)}): an impostor on the router; refusing to guess (set "
                "Zenoh access control, or pin the service with service_id=)"
            )
        logger.debug("%s: service session %s", self.keys.prefix, zids[0])
        return zids[0]
