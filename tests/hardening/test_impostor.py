"""Only the service answers (issue 16 finding 1): an impostor on the same router never gets a
reply accepted by ``NgmClient``.

Without access control, anyone on the router may declare ``ngm/<m>/query/sdf`` and answer a
planner (``sdf=-42``: false free space). The client accepts a reply only from the session named
by the service's liveliness token ``ngm/<m>/svc/<session id>``:

- an impostor queryable that answers every SDF and status query (it wins the race on a
  loopback router) is refused each time, with a warning naming its session;
- an impostor that also declares a service token for the map makes a client that has not yet
  discovered the service refuse loudly (two sessions claim the map) instead of guessing;
- once the real service is gone, the impostor's replies alone give ``NgmUnavailable``.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np
import pytest
import zenoh

from ngm_client import NgmClient, NgmUnavailable
from ngm_schemas import ENCODING, MapKeys, SdfReply, StatusReply, decode, encode

KEYS = MapKeys()
POINTS = np.array([[0.0, 0.0, 1.0], [0.3, 0.1, 2.0]], np.float32)


class Impostor:
    """A session that answers the map's SDF and status queries with lies, at once."""

    def __init__(self, session: zenoh.Session, status: StatusReply) -> None:
        lie = SdfReply(
            sdf_m=np.full(len(POINTS), -42.0, np.float32),
            observed=np.ones(len(POINTS), bool),
            map_version=999,
        )
        self.replies = {
            KEYS.sdf: encode(lie),
            KEYS.status: encode(status.model_copy(update={"keyframes": 999})),
        }
        self.queries = 0
        self.session = session
        self._entities = [
            session.declare_queryable(key, self._answer, complete=True) for key in self.replies
        ]

    def _answer(self, query: zenoh.Query) -> None:
        self.queries += 1
        query.reply(query.key_expr, self.replies[str(query.key_expr)], encoding=ENCODING)

    def claim_the_map(self) -> Any:
        """Also declare a service token for the map."""
        token = self.session.liveliness().declare_token(KEYS.service(str(self.session.zid())))
        self._entities.append(token)
        return token

    def close(self) -> None:
        for entity in self._entities:
            entity.undeclare()


def _honest_status(zclient: Any) -> StatusReply:
    reply = next(iter(zclient().get(KEYS.status, timeout=10)))
    return decode(reply.ok.payload.to_bytes(), StatusReply)


@pytest.fixture
def service(make_service: Any, zclient: Any, frames: list[Any]) -> Any:
    svc = make_service(engine={"mode": "continuous", "ack": "accepted"})
    ngm = NgmClient(zclient(), timeout_s=30.0)
    ngm.wait_until_ready(30.0)
    f = frames[0]
    ngm.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    return svc


def test_impostor_replies_are_refused(
    service: Any, zclient: Any, caplog: pytest.LogCaptureFixture
) -> None:
    impostor = Impostor(zclient(), _honest_status(zclient))
    ngm = NgmClient(zclient(), timeout_s=10.0)
    with caplog.at_level(logging.WARNING, logger="ngm_client"):
        for _ in range(20):
            res = ngm.sdf(POINTS)
            assert res.map_version != 999 and not np.any(res.sdf_m == -42.0)
            assert ngm.status().keyframes != 999
    assert impostor.queries >= 40  # it got every query and answered each one
    impostor_zid = str(impostor.session.zid())
    assert any(impostor_zid in r.getMessage() for r in caplog.records), "refused silently"
    impostor.close()


def test_impostor_claiming_the_map_is_refused_loudly(service: Any, zclient: Any) -> None:
    impostor = Impostor(zclient(), _honest_status(zclient))
    impostor.claim_the_map()
    ngm = NgmClient(zclient(), timeout_s=10.0)  # has not discovered the service yet
    with pytest.raises(NgmUnavailable, match="2 sessions claim to be the map's service"):
        ngm.sdf(POINTS)
    pinned = NgmClient(zclient(), timeout_s=10.0, service_id=str(service.session.zid()))
    assert pinned.sdf(POINTS).map_version != 999
    impostor.close()


def test_impostor_alone_gives_unavailable(service: Any, zclient: Any) -> None:
    impostor = Impostor(zclient(), _honest_status(zclient))
    ngm = NgmClient(zclient(), timeout_s=5.0)
    assert ngm.sdf(POINTS).map_version != 999  # discovered the real service
    service.close()
    with pytest.raises(NgmUnavailable, match=r"refused \d+ replies of other sessions"):
        ngm.sdf(POINTS)
    impostor.close()
