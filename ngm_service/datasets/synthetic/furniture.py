"""Furniture-like primitives made of boxes: tables, shelves, cabinets, stools.

Each function adds one item standing on the floor (z = 0) with its footprint
``[x0, x1] x [y0, y1]``; ``front`` is the horizontal direction the open side faces (shelves).
"""

from __future__ import annotations

import numpy as np

from ngm_service.datasets.synthetic.builder import MeshBuilder


def table(b: MeshBuilder, x0, y0, x1, y1, height: float, material: int, leg_material: int):
    """A table: a 4 cm top and four 5 cm legs."""
    top = 0.04
    b.box((x0, y0, height - top), (x1, y1, height), material)
    leg = 0.05
    for lx, ly in ((x0, y0), (x1 - leg, y0), (x0, y1 - leg), (x1 - leg, y1 - leg)):
        b.box((lx, ly, 0.0), (lx + leg, ly + leg, height - top), leg_material, skip_bottom=True)


def cabinet(b: MeshBuilder, x0, y0, x1, y1, height: float, material: int):
    """A closed box standing on the floor."""
    b.box((x0, y0, 0.0), (x1, y1, height), material, skip_bottom=True)


def stool(b: MeshBuilder, x0, y0, x1, y1, height: float, material: int):
    """A seat slab on a central post."""
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    b.box((x0, y0, height - 0.05), (x1, y1, height), material)
    b.box(
        (cx - 0.04, cy - 0.04, 0.0),
        (cx + 0.04, cy + 0.04, height - 0.05),
        material,
        skip_bottom=True,
    )


def shelf(
    b: MeshBuilder,
    x0,
    y0,
    x1,
    y1,
    height: float,
    front: tuple[int, int],
    material: int,
    board_material: int,
    n_boards: int = 3,
):
    """An open shelf: back, two sides, top and ``n_boards`` boards; open towards ``front``.

    Args:
        b: Mesh builder.
        x0, y0, x1, y1: Footprint.
        height: Total height.
        front: Unit axis direction of the open side, e.g. ``(0, 1)`` for +y.
        material: Frame material.
        board_material: Board material.
        n_boards: Boards between bottom and top.
    """
    t = 0.03
    lo, hi = np.array([x0, y0, 0.0]), np.array([x1, y1, height])
    fax = 0 if front[0] != 0 else 1  # axis of the open side's normal
    sax = 1 - fax  # axis along the shelf's width
    back = lo.copy(), hi.copy()
    if (front[0] + front[1]) > 0:  # open towards +axis: back panel at the low side
        back[1][fax] = lo[fax] + t
    else:
        back[0][fax] = hi[fax] - t
    b.box(back[0], back[1], material, skip_bottom=True)
    for side in (0, 1):
        s_lo, s_hi = lo.copy(), hi.copy()
        if side == 0:
            s_hi[sax] = lo[sax] + t
        else:
            s_lo[sax] = hi[sax] - t
        b.box(s_lo, s_hi, material, skip_bottom=True)
    inner_lo, inner_hi = lo.copy(), hi.copy()
    inner_lo[sax] += t
    inner_hi[sax] -= t
    if (front[0] + front[1]) > 0:
        inner_lo[fax] += t
    else:
        inner_hi[fax] -= t
    levels = np.linspace(0.0, height - t, n_boards + 2)
    for k, z in enumerate(levels):
        mat = material if k in (0, len(levels) - 1) else board_material
        lo_k, hi_k = inner_lo.copy(), inner_hi.copy()
        lo_k[2], hi_k[2] = z, z + t
        b.box(lo_k, hi_k, mat, skip_bottom=(k == 0))
