"""Two writers on one map (issue 15 item 4): one writer lease per map, the loser gets CONFLICT.

Two front-ends (two Zenoh sessions, writer ids ``front-a`` and ``front-b``) send keyframes and
graph updates to one map through the real service. The first one to write holds the lease: the
other's keyframes and graph updates are refused with ``NgmConflict`` naming the holder, and
nothing of them is stored (keyframe count and graph seq stay the holder's). The lease outlives
an idle holder while its liveliness token is up, and ``writer_lease_s`` after its session
closed; then the other writer takes the map, and the first one is refused in turn.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ngm_client import NgmClient, NgmConflict
from ngm_service.core.errors import Conflict as NgmConflictDomain
from ngm_service.engine.writer_lease import WriterLease
from tests.hardening.load_probe import wait_for

HOLD_S = 1.5


def _send(ngm: NgmClient, kid: int, frames: list[Any]) -> Any:
    f = frames[kid % len(frames)]
    return ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)


@pytest.mark.timeout(120)
def test_two_writers_the_second_gets_conflict_never_a_mixed_graph(
    make_service: Any, zclient: Any, frames: list[Any]
) -> None:
    make_service(engine={"mode": "continuous", "ack": "accepted", "writer_lease_s": HOLD_S})
    a = NgmClient(zclient(), writer_id="front-a", timeout_s=30.0)
    b = NgmClient(zclient(), writer_id="front-b", timeout_s=30.0)
    a.wait_until_ready(30.0)
    assert not _send(a, 0, frames).duplicate
    assert not _send(a, 1, frames).duplicate
    a.update_graph(1, {0: frames[0].T_W_C, 1: frames[1].T_W_C})

    with pytest.raises(NgmConflict, match="written by 'front-a'"):
        _send(b, 10, frames)
    with pytest.raises(NgmConflict, match="written by 'front-a'"):
        b.update_graph(5, {0: np.eye(4)})
    wait_for(
        lambda: a.status().keyframes == 2 and a.status().last_graph_seq == 1,
        20.0,
        "the keyframes to be stored",
    )
    time.sleep(0.3)  # acked on accept: anything of front-b's would be applied by now
    assert a.status().keyframes == 2 and a.status().last_graph_seq == 1

    time.sleep(HOLD_S + 0.5)  # idle, but its token is up: still its map
    with pytest.raises(NgmConflict):
        _send(b, 10, frames)
    assert _send(a, 2, frames).duplicate is False

    a.session.close()  # its token goes; the lease lasts HOLD_S more
    with pytest.raises(NgmConflict):
        _send(b, 10, frames)
    time.sleep(HOLD_S + 0.5)
    assert not _send(b, 10, frames).duplicate  # front-b took the map over
    wait_for(lambda: b.status().keyframes == 4, 20.0, "the keyframes to be stored")

    a2 = NgmClient(zclient(), writer_id="front-a", timeout_s=30.0)
    with pytest.raises(NgmConflict, match="written by 'front-b'"):
        _send(a2, 3, frames)
    assert b.status().keyframes == 4


def test_the_lease_survives_a_restart_of_the_service(tmp_path: Path) -> None:
    path = tmp_path / "writer.json"
    lease = WriterLease(hold_s=30.0, path=path)
    lease.claim("front-a", now_s=0.0)
    restarted = WriterLease(hold_s=30.0, path=path)  # the holder gets hold_s to come back
    with pytest.raises(NgmConflictDomain):
        restarted.claim("front-b")
    restarted.claim("front-a")
    assert oct(path.stat().st_mode & 0o777) == "0o600"


def test_anonymous_writers_count_as_one_and_a_lapsed_lease_moves() -> None:
    lease = WriterLease(hold_s=1.0)
    lease.claim(None, now_s=0.0)
    lease.claim(None, now_s=0.5)
    with pytest.raises(NgmConflictDomain, match="'anonymous'"):
        lease.claim("front-a", now_s=1.2)
    lease.claim("front-a", now_s=1.6)  # 1.1 s after the last anonymous write
    lease.presence("front-a", up=True, now_s=1.6)
    with pytest.raises(NgmConflictDomain):
        lease.claim("front-b", now_s=100.0)  # token up: held however long idle
    lease.presence("front-a", up=False, now_s=100.0)
    with pytest.raises(NgmConflictDomain):
        lease.claim("front-b", now_s=100.5)
    lease.claim("front-b", now_s=101.5)
