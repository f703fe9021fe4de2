"""Procedural surface colour for synthetic scenes, evaluated at ray hit points.

Every face carries a material (two colours, a pattern and a pattern scale) and the index of the
world axis its normal follows (the scenes are axis-aligned), which picks the two in-plane world
coordinates the pattern is drawn in. Patterns: checker, stripes, tiles with grout lines and
smooth value noise, plus a fine hash noise over 1-4 cm blocks and a per-axis shading factor, so
images carry photometric gradients at several scales. Each material is pre-rendered into a
seamless periodic tile (``TILE_CELLS`` pattern cells, ``TILE_RES`` texels per side) and looked
up by nearest texel at the hit point: one gather per pixel. Pure numpy, deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PATTERNS = ("checker", "stripes", "tiles", "noise")
_AXIS_SHADE = np.array([0.86, 0.74, 1.0], dtype=np.float32)


@dataclass(frozen=True)
class Materials:
    """A table of materials.

    Attributes:
        color_a: ``[M, 3]`` float32 primary colours (0..255).
        color_b: ``[M, 3]`` float32 secondary colours.
        pattern: ``[M]`` int pattern index into ``PATTERNS``.
        scale_m: ``[M]`` float pattern period in metres.
        seed: ``[M]`` uint32 noise seeds.
    """

    color_a: np.ndarray
    color_b: np.ndarray
    pattern: np.ndarray
    scale_m: np.ndarray
    seed: np.ndarray


def random_materials(rng: np.random.Generator, n: int) -> Materials:
    """``n`` random, clearly distinct materials."""
    hue = (rng.permutation(n) + rng.uniform(0, 0.5, n)) / n
    sat = rng.uniform(0.25, 0.8, n)
    val = rng.uniform(0.45, 0.95, n)
    a = _hsv_to_rgb(hue, sat, val)
    b = _hsv_to_rgb(
        (hue + rng.uniform(0.08, 0.5, n)) % 1.0,
        sat * rng.uniform(0.3, 1.0, n),
        val * rng.uniform(0.35, 0.8, n),
    )
    return Materials(
        color_a=(a * 255).astype(np.float32),
        color_b=(b * 255).astype(np.float32),
        pattern=rng.integers(0, len(PATTERNS), n),
        scale_m=rng.uniform(0.12, 0.6, n),
        seed=rng.integers(1, 2**31 - 1, n).astype(np.uint32),
    )


def _hsv_to_rgb(h, s, v) -> np.ndarray:
    i = np.floor(h * 6.0).astype(int) % 6
    f = h * 6.0 - np.floor(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    table = np.stack(
        [
            np.stack(c, -1)
            for c in [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)]
        ],
        0,
    )
    return table[i, np.arange(len(h))]


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Uniform [0, 1) float32 from integer lattice coordinates (wrapping uint32 arithmetic)."""
    # float -> int64 -> uint32: negative coordinates wrap instead of hitting undefined casts
    h = ix.astype(np.int64).astype(np.uint32) * np.uint32(0x8DA6B343)
    h ^= iy.astype(np.int64).astype(np.uint32) * np.uint32(0xD8163841)
    h ^= seed * np.uint32(0xCB1AB31F)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0x5BD1E995)
    h ^= h >> np.uint32(15)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _value_noise(x: np.ndarray, y: np.ndarray, seed: np.ndarray, period: int) -> np.ndarray:
    ix, iy = np.floor(x), np.floor(y)
    fx, fy = (x - ix).astype(np.float32), (y - iy).astype(np.float32)
    ix, iy = ix.astype(np.int64), iy.astype(np.int64)
    sx, sy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
    i0, i1, j0, j1 = ix % period, (ix + 1) % period, iy % period, (iy + 1) % period
    n00, n10 = _hash01(i0, j0, seed), _hash01(i1, j0, seed)
    n01, n11 = _hash01(i0, j1, seed), _hash01(i1, j1, seed)
    return (n00 * (1 - sx) + n10 * sx) * (1 - sy) + (n01 * (1 - sx) + n11 * sx) * sy


TILE_CELLS = 4  # pattern cells per texture tile side
TILE_RES = 256  # texels per tile side (power of two)


def build_atlas(materials: Materials, res: int = TILE_RES, used=None) -> np.ndarray:
    """Periodic texture tiles ``[M, res, res, 3]`` uint8, one per material.

    A tile spans ``TILE_CELLS`` pattern cells (``TILE_CELLS * scale_m`` metres) per side and
    wraps seamlessly; fine noise varies over 4x4-texel blocks. Only the materials in ``used``
    (default: all) are drawn; the other tiles stay black.
    """
    n = len(materials.pattern)
    todo = range(n) if used is None else sorted({int(m) for m in used})
    g = (np.arange(res, dtype=np.float32) + 0.5) * (TILE_CELLS / res)
    a, b = np.meshgrid(g, g, indexing="xy")  # a along u (columns), b along v (rows)
    atlas = np.zeros((n, res, res, 3), dtype=np.uint8)
    blocks = np.arange(res) // 4
    bu, bv = np.meshgrid(blocks, blocks, indexing="xy")
    for m in todo:
        seed = np.full(a.shape, materials.seed[m], dtype=np.uint32)
        name = PATTERNS[int(materials.pattern[m])]
        if name == "checker":
            w = (np.floor(a) + np.floor(b)) % 2
        elif name == "stripes":
            w = (np.floor(2 * a) % 2) * 0.8 + 0.1
        elif name == "tiles":
            fa, fb = np.floor(a), np.floor(b)
            grout = (a - fa < 0.06) | (b - fb < 0.06)
            w = np.where(grout, 1.0, 0.25 * _hash01(fa, fb, seed))
        else:
            w = _value_noise(2 * a, 2 * b, seed, period=2 * TILE_CELLS)
        fine = _hash01(bu, bv, seed) - 0.5
        col = materials.color_a[m] * (1 - w[..., None]) + materials.color_b[m] * w[..., None]
        col = col + 24.0 * fine[..., None]
        atlas[m] = np.clip(col, 0, 255).astype(np.uint8)
    return atlas


@dataclass(frozen=True)
class FaceStyle:
    """Per-face texture lookup tables.

    Attributes:
        axis: ``[F]`` normal axis per face.
        tile_base: ``[F]`` int32 offset of the face's tile in ``atlas`` (``tile * res * res``).
        texels_per_m: ``[F]`` texture resolution on that face.
        atlas: ``[T * res * res, 3]`` flattened tiles, one per used (material, axis) pair, with
            the axis shading baked in.
        res: Tile resolution.
    """

    axis: np.ndarray
    tile_base: np.ndarray
    texels_per_m: np.ndarray
    atlas: np.ndarray
    res: int

    @staticmethod
    def build(materials: Materials, face_material: np.ndarray, face_axis: np.ndarray):
        """Expand ``materials`` to faces and render the texture tiles."""
        m = np.asarray(face_material, dtype=np.int64)
        ax = np.asarray(face_axis, dtype=np.int64)
        base = build_atlas(materials, used=np.unique(m)).astype(np.float32)
        res = base.shape[1]
        pairs, tile = np.unique(np.stack([m, ax], 1), axis=0, return_inverse=True)
        shaded = base[pairs[:, 0]] * _AXIS_SHADE[pairs[:, 1]][:, None, None, None]
        return FaceStyle(
            axis=ax.astype(np.int8),
            tile_base=(tile.reshape(-1) * res * res).astype(np.int32),
            texels_per_m=(res / (TILE_CELLS * materials.scale_m[m])).astype(np.float32),
            atlas=np.clip(shaded, 0, 255).astype(np.uint8).reshape(-1, 3),
            res=res,
        )


def shade(style: FaceStyle, p_W: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
    """Colour of surface points (nearest-texel lookup in the face's tile).

    Args:
        style: Per-face tables (:meth:`FaceStyle.build`).
        p_W: ``[N, 3]`` surface points.
        face_ids: ``[N]`` face of each point.

    Returns:
        uint8 ``[N, 3]`` RGB.
    """
    p = np.asarray(p_W, dtype=np.float32)
    axis = style.axis[face_ids]
    u = np.where(axis == 0, p[:, 1], p[:, 0])  # in-plane world coordinates
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    k = style.texels_per_m[face_ids]
    mask = np.int32(style.res - 1)
    u *= k
    v *= k
    iu = np.floor(u, out=u).astype(np.int32) & mask
    iv = np.floor(v, out=v).astype(np.int32) & mask
    iv *= np.int32(style.res)
    iv += iu
    iv += style.tile_base[face_ids]
    return style.atlas[iv]
