"""Fuzz: ≥ 1,000 hostile requests to every endpoint of a running service (issue 4 item 3).

Raw ``session.get`` (not ``NgmClient``, which validates before sending). Each query must get
exactly one reply, an ``ErrorReply`` (``application/msgpack``) whose code matches the schema
layer's verdict; semantic attacks (stale graph ``seq``, unknown keyframe ids in a stale update)
must be acknowledged as duplicates without a change, and a new ``seq`` naming keyframe ids the
map never received gets NOT_FOUND (and leaves the seq free). Afterwards status still answers,
the map (status counters, SDF at probe points) and the write-ahead log are byte-for-byte
unchanged, and RSS grew less than 300 MB. Seeded (``NGM_FUZZ_SEED``), bounded (``NGM_FUZZ_N``
requests).
"""

from __future__ import annotations

import hashlib
import os
import random
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from ngm_client import NgmClient, NgmNotFound
from ngm_schemas import ENCODING, Ack, ErrorCode, ErrorReply, MapKeys, decode
from tests.hardening.hostile import (
    MODELS,
    _pack,
    expected_code,
    hostile_rejected,
    unknown_keyframes,
    valid,
)

SEED = int(os.environ.get("NGM_FUZZ_SEED", "1234"))
N_REQUESTS = int(os.environ.get("NGM_FUZZ_N", "1500"))
MAX_QUERY_POINTS = 2_000
RSS_BUDGET_MB = 300.0
TIME_BUDGET_S = 60.0


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _wal_digest(data_dir: Path) -> str:
    h = hashlib.sha256()
    for p in sorted((data_dir / "wal").glob("*.log")):
        h.update(p.name.encode())
        h.update(p.read_bytes())
    return h.hexdigest()


def _map_digest(ngm: NgmClient, probes: np.ndarray) -> tuple[Any, ...]:
    st = ngm.status()
    sdf = ngm.sdf(probes)
    counters = (st.keyframes, st.fields, st.iterations, st.map_version, st.last_graph_seq)
    return (*counters, hashlib.sha256(np.asarray(sdf.sdf_m).tobytes()).hexdigest())


def _get(session: zenoh.Session, key: str, payload: bytes) -> list[Any]:
    replies = session.get(
        key,
        payload=payload,
        encoding=ENCODING,
        timeout=10.0,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    return list(replies)


@pytest.fixture
def fuzz_service(make_service, tmp_path: Path) -> Any:
    return make_service(
        engine={"mode": "lockstep"},
        training={"iterations_per_frame": 1},
        transport={"max_query_points": MAX_QUERY_POINTS},
        storage={"data_dir": str(tmp_path / "data")},
    )


def _seed_map(ngm: NgmClient, frames: list[Any]) -> None:
    for i, f in enumerate(frames[:2]):
        ngm.add_keyframe(i, f.rgb, f.depth_m, f.intrinsics, f.T_W_C, timestamp_s=float(i))
    ngm.update_graph(5, {0: frames[0].T_W_C, 1: frames[1].T_W_C})


def _semantic(rng: random.Random) -> tuple[str, str, bytes]:
    """Graph attacks that are valid messages: stale seqs, unknown ids in a stale update (both
    duplicates) and unknown ids in a new update (NOT_FOUND)."""
    if rng.random() < 0.4:
        return "graph", *unknown_keyframes(rng, seq=rng.randint(6, 10**6))
    msg = valid("graph", seq=rng.randint(0, 5))
    if rng.random() < 0.5:
        msg["poses"][0]["keyframe_id"] = rng.randint(10**6, 10**9)
        return "graph", "unknown_id_stale_seq", _pack(msg)
    return "graph", "out_of_order_seq", _pack(msg)


def _oversize(rng: random.Random) -> tuple[str, str, bytes]:
    """Valid SDF requests over this service's point limit (a handler check, not the schema)."""
    n = MAX_QUERY_POINTS + rng.randint(1, 5_000)
    msg = valid("sdf")
    pts = np.zeros((n, 3), np.float32)
    msg["points"] = {"dtype": "<f4", "shape": [n, 3], "data": pts.tobytes()}
    return "sdf", "oversize_points", _pack(msg)


def test_fuzz_every_endpoint(fuzz_service: Any, zrouter: str, zclient: Any, frames: list) -> None:
    t0 = time.monotonic()
    rng = random.Random(SEED)
    # the raw payloads carry no writer id: the seeding client writes as the same writer
    ngm = NgmClient.connect(zrouter, timeout_s=30.0, writer_id="anonymous")
    try:
        ngm.wait_until_ready(30.0)
        _seed_map(ngm, frames)
        probes = np.asarray(rng.random() + np.random.default_rng(SEED).random((64, 3)), np.float32)
        data_dir = fuzz_service.settings.storage.data_dir
        before, wal_before, rss_before = _map_digest(ngm, probes), _wal_digest(data_dir), _rss_mb()
        session = zclient()
        keys = MapKeys(fuzz_service.settings.transport.map_id)
        key_of = {ep: getattr(keys, ep) for ep in MODELS}
        counts: Counter[str] = Counter()
        by_code: Counter[str] = Counter()
        problems: list[str] = []
        endpoints = [ep for ep in MODELS if ep != "frame"]
        for i in range(N_REQUESTS):
            roll = rng.random()
            if roll < 0.05:
                ep, cat, payload = _semantic(rng)
            elif roll < 0.08:
                ep, cat, payload = _oversize(rng)
            elif roll < 0.13:
                ep = "frame"
                cat, payload = hostile_rejected(ep, rng)
                session.put(key_of[ep], payload, encoding=ENCODING)
                counts["frame_puts"] += 1
                continue
            else:
                ep = endpoints[i % len(endpoints)]
                cat, payload = hostile_rejected(ep, rng)
            counts["sent"] += 1
            counts[f"cat:{cat}"] += 1
            replies = _get(session, key_of[ep], payload)
            if len(replies) != 1:
                counts["missing" if not replies else "extra"] += 1
                problems.append(f"{ep}/{cat}: {len(replies)} replies")
                continue
            rep = replies[0]
            if cat in ("out_of_order_seq", "unknown_id_stale_seq"):
                ok = rep.ok is not None and decode(rep.ok.payload.to_bytes(), Ack).duplicate
                counts["duplicate_acks" if ok else "wrong"] += 1
                if not ok:
                    problems.append(f"{ep}/{cat}: not a duplicate ack")
                continue
            if rep.err is None or str(rep.err.encoding) != ENCODING:
                counts["wrong"] += 1
                problems.append(f"{ep}/{cat}: not a msgpack ErrorReply")
                continue
            err = decode(rep.err.payload.to_bytes(), ErrorReply)
            want = ErrorCode.INVALID_REQUEST if cat == "oversize_points" else None
            want = ErrorCode.NOT_FOUND if cat.startswith("unknown_id_") else want
            want = want or expected_code(ep, payload)
            counts["error_replies"] += 1
            by_code[err.code.value] += 1
            if err.code != want:
                counts["wrong"] += 1
                problems.append(f"{ep}/{cat}: {err.code.value} != {want}: {err.message[:80]}")
        assert ngm.status(timeout_s=10.0).ready, "status does not answer after the fuzz"
        after, wal_after, rss_after = _map_digest(ngm, probes), _wal_digest(data_dir), _rss_mb()
        assert not ngm.update_graph(6, {0: frames[0].T_W_C}).duplicate  # refused seqs stay free
    finally:
        ngm.close()
    elapsed = time.monotonic() - t0
    print(
        f"\nfuzz seed={SEED}: {counts['sent']} requests + {counts['frame_puts']} frame puts in "
        f"{elapsed:.1f} s; {counts['error_replies']} error replies {dict(by_code)}, "
        f"{counts['duplicate_acks']} duplicate acks, {counts['missing']} missing, "
        f"{counts['wrong']} wrong; RSS {rss_before:.0f} -> {rss_after:.0f} MB"
    )
    print({k: v for k, v in counts.items() if k.startswith("cat:")})
    assert not problems, problems[:20]
    assert counts["sent"] >= 1_000 or N_REQUESTS < 1_000
    assert after == before, "stored map changed"
    assert wal_after == wal_before, "the write-ahead log changed"
    assert rss_after - rss_before < RSS_BUDGET_MB
    assert elapsed < TIME_BUDGET_S


def test_truncations_of_one_keyframe(fuzz_service: Any, zrouter: str, zclient: Any) -> None:
    """Every prefix length class of a valid keyframe is refused with INVALID_REQUEST."""
    session = zclient()
    key = MapKeys(fuzz_service.settings.transport.map_id).keyframe
    data = msgpack.packb(valid("keyframe"), use_bin_type=True)
    cuts = sorted({1, 2, len(data) // 2, len(data) - 1, *range(3, len(data), 97)})
    for cut in cuts:
        (rep,) = _get(session, key, data[:cut])
        assert rep.err is not None
        assert decode(rep.err.payload.to_bytes(), ErrorReply).code == ErrorCode.INVALID_REQUEST


def test_unknown_keyframe_ids_raise_not_found(fuzz_service: Any, zrouter: str, frames) -> None:
    """Through the client: NgmNotFound naming the first unknown ids; nothing is applied or
    logged and the seq stays free for the corrected update."""
    data_dir = fuzz_service.settings.storage.data_dir
    with NgmClient.connect(zrouter, timeout_s=30.0) as ngm:
        ngm.wait_until_ready(30.0)
        _seed_map(ngm, frames)
        st, wal = ngm.status(), _wal_digest(data_dir)
        unknown = {k: frames[0].T_W_C for k in range(100, 108)}
        with pytest.raises(NgmNotFound, match=r"poses: keyframes 100, 101, 102, 103, 104 and 3"):
            ngm.update_graph(6, {0: frames[0].T_W_C, **unknown})
        with pytest.raises(NgmNotFound, match=r"removed: keyframes 99 "):
            ngm.update_graph(6, {1: frames[1].T_W_C}, removed=[99])
        after = ngm.status()
        assert (after.map_version, after.last_graph_seq) == (st.map_version, st.last_graph_seq)
        assert _wal_digest(data_dir) == wal
        assert not ngm.update_graph(6, {1: frames[1].T_W_C}).duplicate
        assert ngm.status().last_graph_seq == 6
