"""Seeded generators of malformed and hostile request payloads, one family per endpoint.

Every generator starts from a *valid* message (as the msgpack-ready dict of its wire model)
and breaks it in one way: random bytes, truncation, wrong types, wrong shapes, NaN/inf, huge
declared shapes, non-rigid poses, image/intrinsics mismatches, oversize arrays, wrong
``schema_version``. ``expected_code`` decodes a payload the way the service does, so a test can
check that the service's reply code matches the schema layer's verdict.
"""

from __future__ import annotations

import copy
import random
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from ngm_schemas import (
    AdminRequest,
    ErrorCode,
    FrameMsg,
    GraphUpdateMsg,
    KeyframeMsg,
    MeshRequest,
    RenderRequest,
    SchemaError,
    SdfRequest,
    StatusRequest,
    decode,
)

Payload = tuple[str, bytes]
"""(category, payload bytes)."""

MODELS: dict[str, type[Any]] = {
    "keyframe": KeyframeMsg,
    "graph": GraphUpdateMsg,
    "frame": FrameMsg,
    "sdf": SdfRequest,
    "mesh": MeshRequest,
    "render": RenderRequest,
    "status": StatusRequest,
    "save": AdminRequest,
    "reset": AdminRequest,
}
ALLOW_EMPTY = {"status", "save", "reset"}
_EYE = [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


def _arr(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a)
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def _intr(w: int = 8, h: int = 6) -> dict[str, Any]:
    return {"fx": 10.0, "fy": 10.0, "cx": w / 2, "cy": h / 2, "width": w, "height": h}


def valid(endpoint: str, *, keyframe_id: int = 10_000, seq: int = 10_000) -> dict[str, Any]:
    """A valid request of ``endpoint`` as a dict (small arrays)."""
    base: dict[str, Any] = {"schema_version": 1}
    if endpoint == "keyframe":
        rgb = np.full((6, 8, 3), 100, np.uint8)
        depth = np.full((6, 8), 1.5, np.float32)
        base.update(keyframe_id=keyframe_id, timestamp_s=1.0, T_W_C=copy.deepcopy(_EYE))
        base.update(intrinsics=_intr(), rgb=_arr(rgb), depth=_arr(depth), depth_scale=None)
    elif endpoint == "graph":
        base.update(seq=seq, poses=[{"keyframe_id": 0, "T_W_C": copy.deepcopy(_EYE)}])
        base.update(removed=[], edges=[{"from_id": 0, "to_id": 1, "kind": "loop"}])
    elif endpoint == "frame":
        base.update(frame_index=1, timestamp_s=1.0, T_W_C=copy.deepcopy(_EYE))
    elif endpoint == "sdf":
        base.update(points=_arr(np.zeros((4, 3), np.float32)), with_grad=False)
    elif endpoint == "mesh":
        base.update(voxel_size_m=0.1, bounds_min=[0.0, 0.0, 0.0], bounds_max=[0.1, 0.1, 0.1])
    elif endpoint == "render":
        base.update(T_W_C=copy.deepcopy(_EYE), intrinsics=_intr(), outputs=["depth"])
    return base


def _pack(obj: Any) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


_WRONG_VALUES: list[Any] = ["x", [1, 2], {"a": 1}, -1, 1.5, b"\x00" * 3, [[1.0]], -(2**40)]
_BAD_FLOATS = [float("nan"), float("inf"), -float("inf"), 1e308 * 10]


def _non_rigid(rng: random.Random) -> list[list[float]]:
    T = copy.deepcopy(_EYE)
    kind = rng.randrange(4)
    if kind == 0:
        T[0][0] = 2.0  # scaled
    elif kind == 1:
        T[2][2] = -1.0  # reflection
    elif kind == 2:
        T[3] = [0.0, 0.1, 0.0, 1.0]  # projective last row
    else:
        T[0][1] = 0.5  # sheared
    return T


def _pose_field(endpoint: str) -> str | None:
    return {"keyframe": "T_W_C", "frame": "T_W_C", "render": "T_W_C"}.get(endpoint)


def _array_fields(endpoint: str) -> list[str]:
    return {"keyframe": ["rgb", "depth"], "sdf": ["points"]}.get(endpoint, [])


def _mutate(endpoint: str, msg: dict[str, Any], rng: random.Random) -> str:
    """Break ``msg`` in place; returns the category."""
    choices = ["wrong_type", "missing_field", "unknown_field", "nan_inf"]
    if _pose_field(endpoint):
        choices.append("non_rigid")
    if _array_fields(endpoint):
        choices += ["wrong_shape", "huge_shape", "bad_dtype"]
    if endpoint in ("keyframe", "render"):
        choices.append("intrinsics_mismatch")
    if endpoint == "graph":
        choices += ["graph_dup_ids", "non_rigid"]
    cat = rng.choice(choices)
    fields = [k for k in msg if k != "schema_version"] or ["schema_version"]
    if cat == "wrong_type":
        msg[rng.choice(fields)] = rng.choice(_WRONG_VALUES)
    elif cat == "missing_field":
        msg.pop(rng.choice(fields), None)
    elif cat == "unknown_field":
        msg[f"bogus_{rng.randrange(100)}"] = 1
    elif cat == "nan_inf":
        bad = rng.choice(_BAD_FLOATS)
        if endpoint == "sdf":
            pts = np.zeros((4, 3), np.float32)
            pts[rng.randrange(4), rng.randrange(3)] = np.float32(bad)
            msg["points"] = _arr(pts)
        elif "T_W_C" in msg:
            msg["T_W_C"][rng.randrange(3)][rng.randrange(4)] = bad
        elif endpoint == "mesh":
            msg["voxel_size_m"] = bad
        elif endpoint == "graph":
            msg["poses"][0]["T_W_C"][0][3] = bad
        else:
            msg["bogus_nan"] = bad
    elif cat == "non_rigid":
        if endpoint == "graph":
            msg["poses"][0]["T_W_C"] = _non_rigid(rng)
        else:
            msg[_pose_field(endpoint) or "T_W_C"] = _non_rigid(rng)
    elif cat in ("wrong_shape", "huge_shape", "bad_dtype"):
        name = rng.choice(_array_fields(endpoint))
        spec = msg[name]
        if cat == "wrong_shape":
            spec["shape"] = rng.choice([[4, 4], [3], [2, 3, 3, 1], [0, 3], spec["shape"][::-1]])
        elif cat == "huge_shape":
            spec["shape"] = [rng.choice([2**31, 2**40, 10**12]), *spec["shape"][1:]]
        else:
            spec["dtype"] = rng.choice(["<f8", "|O", "<i8", "xx", ">f4"])
    elif cat == "intrinsics_mismatch":
        k = msg["intrinsics"]
        if endpoint == "render":
            k["width"] = rng.choice([4096, 100_000, 0])
        else:
            k[rng.choice(["width", "height"])] += rng.choice([1, -1, 100])
    elif cat == "graph_dup_ids":
        msg["poses"].append(copy.deepcopy(msg["poses"][0]))
    return cat


def hostile(endpoint: str, rng: random.Random) -> Payload:
    """One hostile payload for ``endpoint`` (never a valid request)."""
    kind = rng.choices(["random", "truncated", "version", "mutated"], weights=[2, 2, 1, 5])[0]
    if kind == "random":
        return "random_bytes", rng.randbytes(rng.randint(1, 1500))
    if kind == "truncated":
        data = _pack(valid(endpoint))
        return "truncated", data[: rng.randint(1, len(data) - 1)]
    msg = valid(endpoint)
    if kind == "version":
        msg["schema_version"] = rng.choice([0, 2, 7, 2**31, "1", None, 1.0])
        return "schema_version", _pack(msg)
    return _mutate(endpoint, msg, rng), _pack(msg)


def unknown_keyframes(rng: random.Random, seq: int) -> Payload:
    """A valid graph update with a new ``seq`` naming keyframe ids the map never received (in
    ``poses`` or in ``removed``): the service must refuse it with NOT_FOUND, applying and
    logging nothing."""
    msg = valid("graph", seq=seq)
    unknown = rng.sample(range(10**6, 10**9), rng.randint(1, 8))
    if rng.random() < 0.5:
        msg["poses"] += [{"keyframe_id": k, "T_W_C": copy.deepcopy(_EYE)} for k in unknown]
        return "unknown_id_pose", _pack(msg)
    msg["removed"] = unknown
    return "unknown_id_removed", _pack(msg)


def expected_code(endpoint: str, payload: bytes) -> ErrorCode | None:
    """The code the schema layer gives ``payload`` (None: it is a valid request)."""
    try:
        decode(payload, MODELS[endpoint], allow_empty=endpoint in ALLOW_EMPTY)
    except SchemaError as exc:
        return exc.code
    return None


def hostile_rejected(endpoint: str, rng: random.Random, tries: int = 50) -> Payload:
    """A hostile payload that the schema layer is certain to reject (for destructive keys)."""
    for _ in range(tries):
        cat, data = hostile(endpoint, rng)
        if expected_code(endpoint, data) is not None:
            return cat, data
    return "random_bytes", b"\xc1"  # 0xc1 is never valid msgpack


Generator = Callable[[str, random.Random], Payload]
