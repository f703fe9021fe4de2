"""Payload encoding of write-ahead-log records: keyframes and graph updates, lossless.

A payload is a u32 meta length, JSON meta, then the arrays' blobs in meta order.
"""

from __future__ import annotations

import json
import struct
import zlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ngm_service.core.types import GraphUpdate, Intrinsics, Keyframe

KIND_KEYFRAME, KIND_GRAPH = 1, 2

# -- record payloads: u32 meta length, JSON meta, then the arrays' blobs in meta order --------
#
# Images are stored losslessly with a PNG-style "sub" predictor (each pixel minus its left
# neighbour), split into byte planes, and Huffman-coded by zlib: on this CPU that is ~2x faster
# than PNG level 1 and compresses as well. Depth goes as uint16 when that is bit-exact.

DEPTH_SCALES = (1000.0, 5000.0)  # units per metre that sensors' uint16 depth commonly uses
_U32 = struct.Struct("<I")


class KeyframeCodec:
    """Encodes keyframes, compressing depth on a worker thread while colour runs here."""

    def __init__(self, workers: int) -> None:
        self._pool = ThreadPoolExecutor(workers, "wal-codec") if workers > 0 else None

    def encode_keyframe(self, keyframe: Keyframe) -> bytes:
        """Payload of a keyframe record.

        Raises:
            ValueError: Arrays of the wrong dtype or shape (stored data must round-trip).
        """
        rgb, depth = _checked_images(keyframe)
        job = self._pool.submit(_encode_depth, depth) if self._pool else None
        arrays = [_pack("rgb", rgb, {}), job.result() if job else _encode_depth(depth)]
        arrays.append(_pack("T_W_C", np.asarray(keyframe.T_W_C, "<f8").reshape(4, 4), {}))
        intr = keyframe.intrinsics
        meta = {
            "keyframe_id": int(keyframe.keyframe_id),
            "timestamp_s": float(keyframe.timestamp_s),
            "intrinsics": [float(v) for v in (intr.fx, intr.fy, intr.cx, intr.cy)]
            + [int(intr.width), int(intr.height)],
        }
        return _payload(meta, arrays)

    def close(self) -> None:
        """Stop the worker threads."""
        if self._pool:
            self._pool.shutdown()


def encode_graph(update: GraphUpdate) -> bytes:
    """Payload of a graph-update record (poses stored raw, bit-exact)."""
    ids = sorted(update.poses_W_C)
    poses = np.array([np.asarray(update.poses_W_C[i], "<f8").reshape(4, 4) for i in ids], "<f8")
    meta = {
        "seq": int(update.seq),
        "pose_ids": [int(i) for i in ids],
        "removed": [int(i) for i in update.removed],
        "edges": [[int(a), int(b), str(kind)] for a, b, kind in update.edges],
    }
    return _payload(meta, [_pack("poses_W_C", poses.reshape(len(ids), 4, 4), {})])


def decode_payload(kind: int, payload: bytes) -> Keyframe | GraphUpdate | None:
    """Inverse of the encoders; None for a kind this version does not know."""
    if kind not in (KIND_KEYFRAME, KIND_GRAPH):
        return None
    (meta_len,) = _U32.unpack_from(payload)
    meta = json.loads(payload[_U32.size : _U32.size + meta_len])
    arrays, offset = {}, _U32.size + meta_len
    for spec in meta["arrays"]:
        arrays[spec["name"]] = _unpack(spec, payload[offset : offset + spec["nbytes"]])
        offset += spec["nbytes"]
    if kind == KIND_GRAPH:
        poses = dict(zip(meta["pose_ids"], arrays["poses_W_C"], strict=True))
        edges = tuple((a, b, k) for a, b, k in meta["edges"])
        return GraphUpdate(meta["seq"], poses, tuple(meta["removed"]), edges)
    fx, fy, cx, cy, width, height = meta["intrinsics"]
    return Keyframe(
        meta["keyframe_id"],
        meta["timestamp_s"],
        arrays["rgb"],
        arrays["depth_m"],
        Intrinsics(fx, fy, cx, cy, width, height),
        arrays["T_W_C"],
    )


def _checked_images(keyframe: Keyframe) -> tuple[np.ndarray, np.ndarray]:
    rgb, depth = np.asarray(keyframe.rgb), np.asarray(keyframe.depth_m)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"rgb must be uint8 [H, W, 3], got {rgb.dtype} {rgb.shape}")
    if depth.dtype != np.float32 or depth.shape != rgb.shape[:2]:
        shape = rgb.shape[:2]
        raise ValueError(f"depth_m must be float32 {shape}, got {depth.dtype} {depth.shape}")
    return rgb, depth


def _encode_depth(depth_m: np.ndarray) -> tuple[dict, bytes]:
    """uint16 at a common scale when that reproduces every float32 bit, else the raw bits."""
    for scale in DEPTH_SCALES:
        with np.errstate(over="ignore", invalid="ignore"):  # huge or NaN depth: float path
            units = np.rint(depth_m * np.float32(scale))
        if np.all((units >= 0) & (units <= 65535)):  # false for NaN, so the cast is safe
            u16 = units.astype(np.uint16)
            if np.array_equal(_from_units(u16, scale).view("<u4"), depth_m.view("<u4")):
                return _pack("depth_m", u16, {"scale": scale})
    return _pack("depth_m", np.ascontiguousarray(depth_m, "<f4").view("<u4"), {"view": "<f4"})


def _from_units(units: np.ndarray, scale: float) -> np.ndarray:
    return units.astype(np.float32) / np.float32(scale)


def _pack(name: str, array: np.ndarray, extra: dict) -> tuple[dict, bytes]:
    """Spec and blob of one array: "raw" for floats, "sub-huff" for unsigned 2-D/3-D images."""
    if array.dtype.kind == "f":
        blob, enc = np.ascontiguousarray(array).tobytes(), "raw"
    else:
        array = np.ascontiguousarray(array, array.dtype.newbyteorder("<"))
        residual = array.copy()
        residual[:, 1:] -= array[:, :-1]  # wraps modulo 2**bits, undone exactly by cumsum
        planes = residual.view(np.uint8).reshape(-1, array.dtype.itemsize).T
        packer = zlib.compressobj(1, zlib.DEFLATED, 15, 9, zlib.Z_HUFFMAN_ONLY)
        blob, enc = packer.compress(planes.tobytes()) + packer.flush(), "sub-huff"
    shape = list(array.shape)
    return {
        "name": name,
        "enc": enc,
        "dtype": array.dtype.str,
        "shape": shape,
        "nbytes": len(blob),
        **extra,
    }, blob


def _unpack(spec: dict, blob: bytes) -> np.ndarray:
    dtype, shape = np.dtype(spec["dtype"]), tuple(spec["shape"])
    if spec["enc"] == "raw":
        array = np.frombuffer(blob, dtype).reshape(shape).copy()
    elif spec["enc"] == "sub-huff":
        planes = np.frombuffer(zlib.decompress(blob), np.uint8).reshape(dtype.itemsize, -1)
        residual = np.ascontiguousarray(planes.T).view(dtype).reshape(shape)
        array = np.cumsum(residual, axis=1, dtype=dtype)
    else:
        raise ValueError(f"unknown array encoding {spec['enc']!r}")
    if "scale" in spec:
        return _from_units(array, spec["scale"])
    return array.view(spec["view"]) if "view" in spec else array


def _payload(meta: dict, arrays: list[tuple[dict, bytes]]) -> bytes:
    meta = {**meta, "arrays": [spec for spec, _ in arrays]}
    head = json.dumps(meta, separators=(",", ":"), allow_nan=False).encode()
    return b"".join([_U32.pack(len(head)), head, *(blob for _, blob in arrays)])
