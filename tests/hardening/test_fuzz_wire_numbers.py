"""Wire fuzz of every numeric field: one leaf of a valid message at a time, on the raw wire.

The wire half of the fuzz that would have found the three faults of issue 15 (the client-API
half is ``test_fuzz_arguments.py``): a keyframe of another image size acked then dropped, a
render of size 0 stalling the worker instead of an INVALID_REQUEST at once, validation errors
leaking instead of coded replies.

Against a real service (continuous mode, ``ack="accepted"``, a data dir) seeded with one 64x48
keyframe, valid messages of every endpoint (a keyframe of the map's size, float and uint16
depth, a graph update naming keyframe 0, SDF, mesh, render and status requests) are taken as
the msgpack dicts ``encode`` sends; each dict is walked recursively and exactly one numeric
leaf at a time (ids, seq, timestamps, intrinsics, pose entries, voxel size, bounds,
``depth_scale``, ``schema_version``, every ndarray ``shape`` entry, and the first value inside
every float array) is replaced by each of ``VALUES`` (-1, 0 and 10**7 as ints where the field
is an int, which also gets ``INT_EXTRA``, the int64 boundary). Each request goes out with a raw
``session.get`` and must get exactly one reply within ``REPLY_S``:

* an ``ErrorReply`` (msgpack, ``application/msgpack``) with the code the schema layer gives the
  payload (INVALID_REQUEST, or UNSUPPORTED_VERSION for ``schema_version``), or, for a payload
  the schema accepts, INVALID_REQUEST (a semantic refusal such as another image size),
  NOT_FOUND (a graph update naming keyframes never acked) or CONFLICT (a keyframe id already
  acked, a stale seq); never INTERNAL, never a zenoh timeout; BUSY (back-pressure of the ingest
  queue) is retried as a client does;
* or a success that decodes as the endpoint's reply type with the shapes asked for; a keyframe
  ack is a duplicate iff its id was acked before, a graph ack iff its seq is not newer than the
  newest acked, and every keyframe acked as new is stored (the status count is waited for).

Refusals come at once (``REFUSAL_S``); a keyframe of another, self-consistent size is refused,
not acked. After the fuzz status answers, training iterations still advance (the worker is not
stalled) and an SDF query answers within 2 s.

Defects it found, now fixed: a keyframe 1e30 m away and a keyframe id of 2**63 were acked,
then failed in the mapper (never stored): the schema now bounds translations (100 km) and
integers (int64); keyframes 1e7 m apart made every mesh request INTERNAL (a dense grid over
the whole map): ``test_fuzz_wire_far_keyframes_mesh`` keeps the most spread map the schema
allows meshable.
"""

from __future__ import annotations

import copy
import random
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh

from ngm_client import NgmClient
from ngm_schemas import (
    ENCODING,
    Ack,
    ErrorCode,
    ErrorReply,
    GraphEdgeMsg,
    GraphUpdateMsg,
    IntrinsicsMsg,
    KeyframeMsg,
    KeyframePose,
    MapKeys,
    MeshReply,
    MeshRequest,
    RenderReply,
    RenderRequest,
    SdfReply,
    SdfRequest,
    StatusReply,
    StatusRequest,
    decode,
    encode,
)
from tests.hardening.hostile import expected_code

VALUES: tuple[Any, ...] = (-1, 0, 1e30, float("nan"), float("inf"), -float("inf"), 10**7)
"""What each numeric leaf becomes, in turn (-1, 0 and 10**7 stay ints in an int field)."""

INT_EXTRA: tuple[int, ...] = (2**63, 2**64 - 1)
"""Also tried on int fields: just past int64, and the largest int msgpack carries."""

REPLY_S = 5.0
"""Every request gets its one reply within this."""

REFUSAL_S = 2.0
"""A refusal (an error reply) comes at once: within this."""

BUSY_RETRY_S = 20.0
"""How long a request answered BUSY (the ingest queue is full) is retried."""

MAX_CASES = 2_000
"""Cases above this are sampled deterministically (``SAMPLE_SEED``)."""

SAMPLE_SEED = 15

INGEST = ("keyframe", "keyframe_u16", "graph")
"""Bases sent first; their effects are waited for before the queries."""

ENDPOINT = {"keyframe_u16": "keyframe"}
"""Bases sent to another endpoint than their name."""

REPLY_TYPES: dict[str, type[Any]] = {
    "keyframe": Ack,
    "graph": Ack,
    "sdf": SdfReply,
    "mesh": MeshReply,
    "render": RenderReply,
    "status": StatusReply,
}

Leaf = tuple[Any, ...]


@dataclass
class Case:
    """One request: base message ``base`` with the leaf at ``path`` set to ``value``."""

    base: str
    path: Leaf
    value: Any
    payload: bytes = b""

    @property
    def endpoint(self) -> str:
        return ENDPOINT.get(self.base, self.base)

    @property
    def label(self) -> str:
        return f"{self.base}:{'.'.join(str(p) for p in self.path)}={self.value!r}"


# -- the valid messages -----------------------------------------------------------------------


def _as_dict(msg: Any) -> dict[str, Any]:
    """The msgpack dict of a wire message, exactly as ``encode`` sends it."""
    return msgpack.unpackb(encode(msg), raw=False)


def _pack(obj: dict[str, Any]) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _intrinsics(K: Any, width: int, height: int) -> IntrinsicsMsg:
    """``K`` scaled to a ``width`` x ``height`` image."""
    sx, sy = width / K.width, height / K.height
    return IntrinsicsMsg(
        fx=K.fx * sx, fy=K.fy * sy, cx=K.cx * sx, cy=K.cy * sy, width=width, height=height
    )


def _keyframe(f: Any, *, kid: int = 1, u16: bool = False, step: int = 1) -> KeyframeMsg:
    """Frame ``f`` as a keyframe; ``step`` > 1 subsamples it to another image size."""
    rgb, depth = f.rgb[::step, ::step], f.depth_m[::step, ::step]
    h, w = depth.shape
    return KeyframeMsg(
        keyframe_id=kid,
        timestamp_s=1.5,
        T_W_C=f.T_W_C,
        intrinsics=_intrinsics(f.intrinsics, w, h),
        rgb=np.ascontiguousarray(rgb, np.uint8),
        depth=(depth * 1000).astype(np.uint16) if u16 else np.ascontiguousarray(depth, np.float32),
        depth_scale=1000.0 if u16 else None,
    )


def _bases(frames: list[Any]) -> dict[str, dict[str, Any]]:
    """One valid message per base, as msgpack dicts (ingest bases first)."""
    f0, f1 = frames[0], frames[1]
    T0 = np.asarray(f0.T_W_C)
    ahead = T0[:3, 3] + T0[:3, 2]  # 1 m in front of the first camera
    pts = (ahead + np.array([[0, 0, 0], [0.1, 0, 0], [0, -0.2, 0.3]])).astype(np.float32)
    lo, hi = [float(c) - 0.5 for c in ahead], [float(c) + 0.5 for c in ahead]
    graph = GraphUpdateMsg(
        seq=1,
        poses=[KeyframePose(keyframe_id=0, T_W_C=f0.T_W_C)],
        edges=[GraphEdgeMsg(from_id=0, to_id=0, kind="loop")],
    )
    small = _intrinsics(f0.intrinsics, 8, 6)
    return {
        "keyframe": _as_dict(_keyframe(f1)),
        "keyframe_u16": _as_dict(_keyframe(f1, u16=True)),
        "graph": _as_dict(graph),
        "sdf": _as_dict(SdfRequest(points=pts, with_grad=True, with_color=True)),
        "mesh": _as_dict(
            MeshRequest(voxel_size_m=0.1, bounds_min=lo, bounds_max=hi, format="arrays")
        ),
        "render": _as_dict(
            RenderRequest(T_W_C=f0.T_W_C, intrinsics=small, outputs=["rgb", "depth"])
        ),
        "status": _as_dict(StatusRequest()),
    }


# -- numeric leaves ---------------------------------------------------------------------------

DATA0 = "data[0]"
"""Path tail naming the first value inside a float array's ``data`` bytes."""


def _leaves(obj: Any, path: Leaf = ()) -> Iterator[tuple[Leaf, bool]]:
    """(path, is an int) of every int/float leaf (bools are not numbers here), and of the first
    value of every float ndarray."""
    if isinstance(obj, dict):
        if set(obj) == {"dtype", "shape", "data"} and obj["dtype"] in ("<f4", "<f8"):
            yield (*path, DATA0), False
        for k, v in obj.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaves(v, (*path, i))
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        yield path, isinstance(obj, int)


def _replaced(obj: dict[str, Any], path: Leaf, value: Any) -> dict[str, Any]:
    """A deep copy of ``obj`` with the leaf at ``path`` set to ``value`` (a float unless both
    the field and ``value`` are ints)."""
    out = copy.deepcopy(obj)
    parent: Any = out
    for p in path[:-1]:
        parent = parent[p]
    if path[-1] == DATA0:
        arr = np.frombuffer(parent["data"], np.dtype(parent["dtype"])).copy()
        arr.flat[0] = float(value)  # 1e30 stays finite in float32
        parent["data"] = arr.tobytes()
    else:
        old = parent[path[-1]]
        keep_int = isinstance(old, int) and isinstance(value, int)
        parent[path[-1]] = value if keep_int else float(value)
    return out


def _cases(bases: dict[str, dict[str, Any]]) -> list[Case]:
    """Every (base, leaf, value), sampled down to ``MAX_CASES``; ingest first, the graph seqs
    last (a new seq of 10**7 makes every later base seq stale)."""
    cases: list[Case] = []
    for name, msg in bases.items():
        for path, is_int in _leaves(msg):
            if name == "keyframe_u16" and path != ("depth_scale",):
                continue  # the rest of it is the float keyframe's
            cases += [Case(name, path, v) for v in VALUES + (INT_EXTRA if is_int else ())]
    if len(cases) > MAX_CASES:
        cases = random.Random(SAMPLE_SEED).sample(cases, MAX_CASES)
    order = {name: i for i, name in enumerate(bases)}

    def phase(c: Case) -> tuple[int, int]:
        seq = c.base == "graph" and c.path == ("seq",)
        return (2 if seq else 0 if c.base in INGEST else 1, order[c.base])

    return sorted(cases, key=phase)


# -- sending and judging ----------------------------------------------------------------------


def _get(session: zenoh.Session, key: str, payload: bytes) -> tuple[list[Any], float]:
    t0 = time.monotonic()
    replies = session.get(
        key,
        payload=payload,
        encoding=ENCODING,
        timeout=REPLY_S,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    return list(replies), time.monotonic() - t0


def _busy(replies: list[Any]) -> bool:
    """One reply: ErrorReply BUSY (back-pressure of the ingest queue: retry, not a fault)."""
    if len(replies) != 1 or replies[0].err is None:
        return False
    try:
        return decode(replies[0].err.payload.to_bytes(), ErrorReply).code == ErrorCode.BUSY
    except Exception:  # not an ErrorReply: judged as such
        return False


class Oracle:
    """What the service acked so far, and the checks of every reply."""

    def __init__(self, session: zenoh.Session, keys: MapKeys) -> None:
        self.session = session
        self.keys = keys
        self.acked_keyframes: set[int] = {0}
        self.stored_expected = 1
        self.newest_seq = -1
        self.sent = 0
        self.busy_retries = 0
        self.by_code: Counter[str] = Counter()
        self.max_latency = 0.0
        self.problems: list[str] = []

    def send(self, case: Case) -> None:
        """Send ``case`` (retrying BUSY, as a client does) and judge its reply."""
        key = getattr(self.keys, case.endpoint)
        deadline = time.monotonic() + BUSY_RETRY_S
        self.sent += 1
        while True:
            replies, latency = _get(self.session, key, case.payload)
            self.max_latency = max(self.max_latency, latency)
            if not _busy(replies) or time.monotonic() > deadline:
                break
            self.busy_retries += 1
            time.sleep(0.05)
        self._judge(case, replies, latency)

    def _judge(self, case: Case, replies: list[Any], latency: float) -> None:
        if len(replies) != 1:
            self.by_code["no reply" if not replies else "extra replies"] += 1
            self.problems.append(f"{case.label}: {len(replies)} replies in {latency:.1f} s")
            return
        rep = replies[0]
        if rep.err is None:
            self.by_code["ok"] += 1
            self._judge_ok(case, rep.ok.payload.to_bytes())
            return
        if str(rep.err.encoding) != ENCODING:
            self.by_code["not msgpack"] += 1
            self.problems.append(f"{case.label}: error reply encoded as {rep.err.encoding}")
            return
        try:
            err = decode(rep.err.payload.to_bytes(), ErrorReply)
        except Exception as exc:  # any failure to decode is the finding
            self.by_code["not an ErrorReply"] += 1
            self.problems.append(f"{case.label}: error reply is no ErrorReply: {exc}")
            return
        self.by_code[err.code.value] += 1
        allowed = self._allowed_errors(case)
        if err.code not in allowed:
            self.problems.append(f"{case.label}: {err.code.value}: {err.message[:200]}")
        elif latency > REFUSAL_S:
            self.problems.append(f"{case.label}: refused after {latency:.1f} s, not at once")

    def _allowed_errors(self, case: Case) -> set[ErrorCode]:
        want = expected_code(case.endpoint, case.payload)
        if want is not None:
            return {want}
        allowed = {ErrorCode.INVALID_REQUEST}  # valid to the schema: a semantic refusal
        if case.endpoint == "keyframe":
            if decode(case.payload, KeyframeMsg).keyframe_id in self.acked_keyframes:
                allowed.add(ErrorCode.CONFLICT)  # the same id with other content
        elif case.endpoint == "graph":
            if not self._graph_ids_known(case):
                return {ErrorCode.NOT_FOUND}
            if decode(case.payload, GraphUpdateMsg).seq <= self.newest_seq:
                allowed.add(ErrorCode.CONFLICT)  # a stale seq
        return allowed

    def _graph_ids_known(self, case: Case) -> bool:
        msg = decode(case.payload, GraphUpdateMsg)
        return {p.keyframe_id for p in msg.poses} <= self.acked_keyframes

    def _judge_ok(self, case: Case, data: bytes) -> None:
        ep = case.endpoint
        want = expected_code(ep, case.payload)
        if want is not None:
            self.problems.append(f"{case.label}: answered although the schema says {want.value}")
            return
        try:
            reply = decode(data, REPLY_TYPES[ep])
        except Exception as exc:  # any failure to decode is the finding
            self.problems.append(f"{case.label}: reply is no {REPLY_TYPES[ep].__name__}: {exc}")
            return
        getattr(self, f"_ok_{ep}")(case, reply)

    def _ok_keyframe(self, case: Case, ack: Ack) -> None:
        kid = decode(case.payload, KeyframeMsg).keyframe_id
        if ack.kind != "keyframe" or ack.id != kid:
            self.problems.append(f"{case.label}: ack {ack.kind} {ack.id} for keyframe {kid}")
        if ack.duplicate != (kid in self.acked_keyframes):
            self.problems.append(f"{case.label}: ack duplicate={ack.duplicate} for id {kid}")
        if not ack.duplicate:
            self.acked_keyframes.add(kid)
            self.stored_expected += 1

    def _ok_graph(self, case: Case, ack: Ack) -> None:
        seq = decode(case.payload, GraphUpdateMsg).seq
        if not self._graph_ids_known(case):
            self.problems.append(f"{case.label}: acked an update naming unknown keyframes")
        if ack.kind != "graph" or ack.id != seq or ack.duplicate != (seq <= self.newest_seq):
            self.problems.append(
                f"{case.label}: ack {ack} for seq {seq} (newest {self.newest_seq})"
            )
        self.newest_seq = max(self.newest_seq, seq)

    def _ok_sdf(self, case: Case, rep: SdfReply) -> None:
        n = decode(case.payload, SdfRequest).points.shape[0]
        got = [a.shape if a is not None else None for a in (rep.sdf_m, rep.grad, rep.color)]
        if got != [[n], [n, 3], [n, 3]] or rep.observed.shape != [n]:
            self.problems.append(f"{case.label}: reply shapes {got} for {n} points")

    def _ok_mesh(self, case: Case, rep: MeshReply) -> None:
        if rep.format != "arrays" or rep.vertices is None or rep.faces is None:
            self.problems.append(f"{case.label}: mesh reply without arrays")

    def _ok_render(self, case: Case, rep: RenderReply) -> None:
        K = decode(case.payload, RenderRequest).intrinsics
        got = [a.shape if a is not None else None for a in (rep.rgb, rep.depth_m, rep.normals)]
        if got != [[K.height, K.width, 3], [K.height, K.width], None]:
            self.problems.append(f"{case.label}: render shapes {got} for {K.width}x{K.height}")

    def _ok_status(self, case: Case, rep: StatusReply) -> None:
        if rep.keyframes < 1:
            self.problems.append(f"{case.label}: status lost the map ({rep.keyframes} keyframes)")


# -- the tests --------------------------------------------------------------------------------


@pytest.fixture
def seeded(
    make_service, zrouter: str, frames: list[Any], tmp_path: Path
) -> Iterator[tuple[Any, NgmClient]]:
    """A continuous service acking on accept, with keyframe 0 (64x48) stored; the client
    writes as ``anonymous``, the writer of raw payloads without ``writer_id``."""
    svc = make_service(
        engine={"mode": "continuous", "ack": "accepted"},
        storage={"data_dir": str(tmp_path / "data")},
    )
    ngm = NgmClient.connect(zrouter, timeout_s=30.0, writer_id="anonymous")
    ngm.wait_until_ready(30.0)
    f = frames[0]
    ngm.add_keyframe(0, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
    assert _wait(lambda: ngm.status().keyframes >= 1)
    yield svc, ngm
    ngm.close()


def _wait(cond: Any, timeout_s: float = 20.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.05)
    return True


def _settled(ngm: NgmClient, oracle: Oracle, timeout_s: float = 20.0) -> tuple[bool, int]:
    """Wait until every acked keyframe is stored and the newest acked graph seq applied;
    (settled, keyframes stored), with a pause for keyframes stored beyond the acks."""
    want_seq = None if oracle.newest_seq < 0 else oracle.newest_seq
    ok = _wait(
        lambda: (
            (st := ngm.status()).keyframes >= oracle.stored_expected
            and st.last_graph_seq == want_seq
        ),
        timeout_s,
    )
    time.sleep(0.3)
    return ok, ngm.status().keyframes


def test_fuzz_wire_numeric_fields(seeded: Any, zclient: Any, frames: list[Any]) -> None:
    svc, ngm = seeded
    t0 = time.monotonic()
    bases = _bases(frames)
    for name, msg in bases.items():
        assert expected_code(ENDPOINT.get(name, name), _pack(msg)) is None, f"{name} invalid"
    cases = _cases(bases)
    oracle = Oracle(zclient(), MapKeys(svc.settings.transport.map_id))
    kid, seq = 1000, 1
    settled = stored = None
    for case in cases:
        if settled is None and case.base not in INGEST:
            for step in (2, 4):  # another image size, consistent in itself: refused, not acked
                kid += 1
                other = Case("keyframe", ("image_size",), f"1/{step}")
                other.payload = _pack(_as_dict(_keyframe(frames[2], kid=kid, step=step)))
                acked = oracle.by_code["ok"]
                oracle.send(other)
                if oracle.by_code["ok"] != acked:
                    oracle.problems.append(f"{other.label}: a keyframe of another size acked")
            settled, stored = _settled(ngm, oracle)  # every ack stored, kf 0 back at its pose
        msg = bases[case.base]
        if case.endpoint == "keyframe":
            kid += 1
            msg = {**msg, "keyframe_id": kid}
        elif case.base == "graph":
            seq += 1
            msg = {**msg, "seq": seq}
        case.payload = _pack(_replaced(msg, case.path, case.value))
        oracle.send(case)
    fuzz_s = time.monotonic() - t0

    applied, _ = _settled(ngm, oracle)
    st = ngm.status(timeout_s=10.0)
    it0 = st.iterations
    assert _wait(lambda: ngm.status().iterations > it0), "training stalled after the fuzz"
    t_sdf = time.monotonic()
    sdf = ngm.sdf(_sdf_points(bases), timeout_s=5.0)
    sdf_s = time.monotonic() - t_sdf
    codes = ", ".join(f"{k} {v}" for k, v in sorted(oracle.by_code.items()))
    print(
        f"\nwire numeric fuzz: {oracle.sent} requests ({len(cases)} cases, "
        f"{oracle.busy_retries} BUSY retries) "
        f"in {fuzz_s:.1f} s; "
        f"replies: {codes}; max latency {oracle.max_latency:.2f} s; keyframes acked "
        f"{oracle.stored_expected}, stored {stored}; sdf after {sdf_s:.2f} s"
    )
    assert not oracle.problems, "\n".join(oracle.problems[:40])
    assert settled and stored == oracle.stored_expected, "acked keyframes not all stored"
    assert applied, "the newest acked graph update was not applied"
    assert st.ready and len(sdf.sdf_m) == 3 and sdf_s < 2.0


def _sdf_points(bases: dict[str, dict[str, Any]]) -> np.ndarray:
    spec = bases["sdf"]["points"]
    return np.frombuffer(spec["data"], np.float32).reshape(spec["shape"])


@pytest.mark.parametrize(
    "leaves",
    [pytest.param(((("T_W_C", 0, 3), 1e5), (("T_W_C", 1, 3), 1e5)), id="100km_apart")],
)
def test_fuzz_wire_far_keyframes_mesh(
    seeded: Any, zclient: Any, frames: list[Any], leaves: tuple[tuple[Leaf, Any], ...]
) -> None:
    """The cases's oracle on the cases it leaves out: these keyframes (each acked) are stored,
    and a mesh request afterwards (once every field trained) is answered, not INTERNAL."""
    svc, ngm = seeded
    bases = _bases(frames)
    oracle = Oracle(zclient(), MapKeys(svc.settings.transport.map_id))
    for i, (path, value) in enumerate(leaves):
        case = Case("keyframe", path, value)
        case.payload = _pack(_replaced({**bases["keyframe"], "keyframe_id": 2000 + i}, path, value))
        oracle.send(case)
    settled, stored = _settled(ngm, oracle, timeout_s=5.0)
    assert not oracle.problems, oracle.problems
    assert settled and stored == oracle.stored_expected, (
        f"acked {oracle.stored_expected}, stored {stored}"
    )
    assert _wait(lambda: ngm.status().field_steps_min >= 1)  # every field meshable
    mesh = Case("mesh", ("voxel_size_m",), bases["mesh"]["voxel_size_m"], _pack(bases["mesh"]))
    oracle.send(mesh)
    assert not oracle.problems, oracle.problems
