"""Procedural scenes: textured room shells with door passages and furniture, plus a camera loop.

``make_scene("room" | "apartment", seed)`` is deterministic: the floor plan, the camera path,
the furniture (kept at least ``CLEARANCE_M`` from the path, out of door ways and apart from each
other) and the materials all come from one ``numpy`` generator seeded with ``seed``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from ngm_service.datasets.synthetic import furniture
from ngm_service.datasets.synthetic.builder import MeshBuilder
from ngm_service.datasets.synthetic.layout import (
    Door,
    Layout,
    Room,
    apartment_layout,
    room_layout,
    three_room_layout,
    two_room_layout,
)
from ngm_service.datasets.synthetic.texture import FaceStyle, Materials, random_materials, shade
from ngm_service.datasets.synthetic.trajectory import (
    ClosedPath,
    apartment_loop_path,
    room_scan_path,
)

CLEARANCE_M = 0.7
KINDS = ("room", "apartment")
APARTMENT_LAYOUTS = {2: two_room_layout, 3: three_room_layout, 4: apartment_layout}


@dataclass
class SyntheticScene:
    """A triangle mesh with procedural colour and the camera path that goes with it.

    Attributes:
        name: ``"<kind>-seed<seed>"`` (``"apartment<rooms>-seed<seed>"`` below 4 rooms).
        vertices: ``[V, 3]`` float64.
        faces: ``[F, 3]`` int64.
        face_material: ``[F]`` material per face.
        face_axis: ``[F]`` world axis of each face's normal.
        materials: Material table.
        layout: The floor plan.
        path: The closed camera path.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    face_material: np.ndarray
    face_axis: np.ndarray
    materials: Materials
    layout: Layout
    path: ClosedPath

    @cached_property
    def mesh(self):
        """The mesh as ``trimesh.Trimesh`` (not processed, so face ids match ``faces``)."""
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    @cached_property
    def _style(self) -> FaceStyle:
        return FaceStyle.build(self.materials, self.face_material, self.face_axis)

    def color_fn(self, p_W: np.ndarray, face_ids: np.ndarray) -> np.ndarray:
        """Procedural colour (uint8 ``[N, 3]``) of points ``p_W`` on faces ``face_ids``."""
        return shade(self._style, p_W, face_ids)

    def raycaster(self, threads: int | None = None):
        """A :class:`~ngm_service.datasets.raycast.RayCaster` using the procedural colour."""
        from ngm_service.datasets.raycast import RayCaster

        return RayCaster(self.mesh, color_fn=self.color_fn, threads=threads)

    def colored_mesh(self, max_edge_m: float | None = 0.1):
        """The mesh subdivided to ``max_edge_m`` (None: as is) with vertex colours."""
        import trimesh

        v, f, idx = self.vertices, self.faces, np.arange(len(self.faces))
        if max_edge_m is not None:
            v, f, idx = trimesh.remesh.subdivide_to_size(
                v, f, max_edge_m, max_iter=12, return_index=True
            )
        colors = np.zeros((len(v), 4), dtype=np.uint8)
        colors[:, 3] = 255
        corner_face = np.repeat(idx, 3)
        corner_vert = f.reshape(-1)
        colors[corner_vert, :3] = self.color_fn(v[corner_vert], corner_face)
        return trimesh.Trimesh(v, f, vertex_colors=colors, process=False)

    def write_ply(self, path: str | Path, max_edge_m: float | None = 0.1) -> Path:
        """Write the GT mesh as binary PLY with vertex colours (see :meth:`colored_mesh`)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        self.colored_mesh(max_edge_m).export(path)
        return path


def make_scene(kind: str, seed: int = 0, rooms: int | None = None) -> SyntheticScene:
    """Build the ``"room"`` or ``"apartment"`` scene for ``seed``.

    Args:
        kind: ``"room"`` or ``"apartment"``.
        seed: Seed of everything in the scene.
        rooms: Apartment only: 4 (default, a 2x2 grid), 3 or 2 (smaller rooms, see
            ``layout.three_room_layout`` / ``layout.two_room_layout``).
    """
    if kind not in KINDS:
        raise ValueError(f"unknown synthetic scene {kind!r}; known: {KINDS}")
    if rooms is not None and (kind != "apartment" or rooms not in APARTMENT_LAYOUTS):
        raise ValueError(
            f"rooms={rooms}: only synthetic:apartment takes rooms, one of "
            f"{sorted(APARTMENT_LAYOUTS)}"
        )
    rng = np.random.default_rng(seed)
    if kind == "room":
        layout = room_layout(rng)
        path = room_scan_path(layout, rng)
    else:
        layout = APARTMENT_LAYOUTS[rooms or 4](rng)
        path = apartment_loop_path(layout, rng)
    materials = random_materials(rng, 48)
    b = MeshBuilder()
    mat = iter(rng.permutation(48).tolist() * 4)
    for room in layout.rooms:
        _room_shell(b, room, layout, mat)
    for door in layout.doors:
        _door_passage(b, door, layout.wall_m, next(mat))
    taken: list[tuple[float, float, float, float]] = []
    for room in layout.rooms:
        _furnish(b, room, layout, path, rng, mat, taken, center_table=(kind == "room"))
    v, f, fm, fa = b.arrays()
    name = kind if rooms in (None, 4) else f"{kind}{rooms}"
    return SyntheticScene(f"{name}-seed{seed}", v, f, fm, fa, materials, layout, path)


def _room_shell(b: MeshBuilder, room: Room, layout: Layout, mat) -> None:
    H, t = layout.height, layout.wall_m
    b.rect(2, 0.0, (room.x0, room.y0), (room.x1, room.y1), +1, next(mat))
    b.rect(2, H, (room.x0, room.y0), (room.x1, room.y1), -1, next(mat))
    sides = [
        (0, room.x0, +1, (room.y0, room.y1)),
        (0, room.x1, -1, (room.y0, room.y1)),
        (1, room.y0, +1, (room.x0, room.x1)),
        (1, room.y1, -1, (room.x0, room.x1)),
    ]
    for axis, value, facing, span in sides:
        doors = [
            (d.d0, d.d1, d.height)
            for d in layout.doors
            if d.axis == axis
            and abs(abs(d.c - value) - t / 2) < 1e-6
            and d.d0 >= span[0] - 1e-6
            and d.d1 <= span[1] + 1e-6
        ]
        b.wall(axis, value, span, H, facing, next(mat), doors)


def _door_passage(b: MeshBuilder, d: Door, t: float, material: int) -> None:
    lo, hi = d.c - t / 2, d.c + t / 2
    if d.axis == 0:  # wall x = c; opening along y
        b.rect(1, d.d0, (lo, 0.0), (hi, d.height), +1, material)
        b.rect(1, d.d1, (lo, 0.0), (hi, d.height), -1, material)
        b.rect(2, d.height, (lo, d.d0), (hi, d.d1), -1, material)
        b.rect(2, 0.0, (lo, d.d0), (hi, d.d1), +1, material)
    else:  # wall y = c; opening along x
        b.rect(0, d.d0, (lo, 0.0), (hi, d.height), +1, material)
        b.rect(0, d.d1, (lo, 0.0), (hi, d.height), -1, material)
        b.rect(2, d.height, (d.d0, lo), (d.d1, hi), -1, material)
        b.rect(2, 0.0, (d.d0, lo), (d.d1, hi), +1, material)


def _clear_of(rect, pts: np.ndarray, margin: float) -> bool:
    x0, y0, x1, y1 = rect
    dx = np.maximum(np.maximum(x0 - pts[:, 0], pts[:, 0] - x1), 0.0)
    dy = np.maximum(np.maximum(y0 - pts[:, 1], pts[:, 1] - y1), 0.0)
    return bool(np.all(np.hypot(dx, dy) >= margin))


def _furnish(b, room: Room, layout: Layout, path: ClosedPath, rng, mat, taken, center_table):
    path_xy = path.xy[::4]
    doors_xy = np.array([d.center for d in layout.doors]).reshape(-1, 2)
    n_items = int(rng.integers(3, 6))
    placed = 0
    if center_table:
        w, dpt = rng.uniform(0.9, 1.4), rng.uniform(0.6, 0.9)
        c = path.center
        rect = (c[0] - w / 2, c[1] - dpt / 2, c[0] + w / 2, c[1] + dpt / 2)
        if _clear_of(rect, path_xy, CLEARANCE_M):
            furniture.table(b, *rect, rng.uniform(0.7, 0.78), next(mat), next(mat))
            taken.append(rect)
    for _ in range(60):
        if placed >= n_items:
            break
        kind = ["shelf", "cabinet", "table", "stool"][int(rng.integers(0, 4))]
        w = rng.uniform(0.6, 1.6) if kind != "stool" else rng.uniform(0.35, 0.5)
        dpt = rng.uniform(0.3, 0.45) if kind in ("shelf", "cabinet") else rng.uniform(0.35, 0.8)
        side = int(rng.integers(0, 4))  # 0: west wall, 1: east, 2: south, 3: north
        gap = 0.02
        if side < 2:
            along = rng.uniform(room.y0 + 0.1, room.y1 - 0.1 - w)
            x0 = room.x0 + gap if side == 0 else room.x1 - gap - dpt
            rect = (x0, along, x0 + dpt, along + w)
            front = (1, 0) if side == 0 else (-1, 0)
        else:
            along = rng.uniform(room.x0 + 0.1, room.x1 - 0.1 - w)
            y0 = room.y0 + gap if side == 2 else room.y1 - gap - dpt
            rect = (along, y0, along + w, y0 + dpt)
            front = (0, 1) if side == 2 else (0, -1)
        if not _clear_of(rect, path_xy, CLEARANCE_M):
            continue
        if len(doors_xy) and not _clear_of(rect, doors_xy, 1.2):
            continue
        if any(
            not (
                rect[2] + 0.1 < o[0]
                or o[2] + 0.1 < rect[0]
                or rect[3] + 0.1 < o[1]
                or o[3] + 0.1 < rect[1]
            )
            for o in taken
        ):
            continue
        height = {
            "shelf": rng.uniform(1.2, 2.0),
            "cabinet": rng.uniform(0.5, 1.1),
            "table": rng.uniform(0.7, 0.78),
            "stool": rng.uniform(0.42, 0.5),
        }[kind]
        if kind == "shelf":
            furniture.shelf(
                b, *rect, height, front, next(mat), next(mat), n_boards=int(rng.integers(2, 5))
            )
        elif kind == "cabinet":
            furniture.cabinet(b, *rect, height, next(mat))
        elif kind == "table":
            furniture.table(b, *rect, height, next(mat), next(mat))
        else:
            furniture.stool(b, *rect, height, next(mat))
        taken.append(rect)
        placed += 1
