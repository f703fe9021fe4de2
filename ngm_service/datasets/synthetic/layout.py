"""Floor plans: one room, or a 2x2 apartment whose four rooms are joined in a ring by doors.

World frame: z up, floor at z = 0, metres. Rooms are axis-aligned rectangles separated by walls
of thickness ``wall_m``; a door is an opening from the floor to ``height`` through one wall.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Room:
    """Interior of a room: ``[x0, x1] x [y0, y1]`` (metres)."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def center(self) -> np.ndarray:
        """Centre ``(x, y)``."""
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    @property
    def size(self) -> np.ndarray:
        """Extent ``(dx, dy)``."""
        return np.array([self.x1 - self.x0, self.y1 - self.y0])


@dataclass(frozen=True)
class Door:
    """An opening through the wall ``x[axis] = c`` (axis 0: wall of constant x, 1: constant y).

    Attributes:
        axis: Normal axis of the wall.
        c: Coordinate of the wall's mid-plane.
        d0: Start of the opening along the wall.
        d1: End of the opening along the wall.
        height: Opening height.
    """

    axis: int
    c: float
    d0: float
    d1: float
    height: float

    @property
    def center(self) -> np.ndarray:
        """Centre ``(x, y)`` of the opening at floor level."""
        m = (self.d0 + self.d1) / 2
        return np.array([self.c, m]) if self.axis == 0 else np.array([m, self.c])

    @property
    def normal(self) -> np.ndarray:
        """Unit horizontal normal of the wall (``+x`` or ``+y``)."""
        return np.array([1.0, 0.0]) if self.axis == 0 else np.array([0.0, 1.0])


@dataclass(frozen=True)
class Layout:
    """A floor plan.

    Attributes:
        rooms: Room interiors.
        doors: Openings (each joins two rooms).
        height: Floor-to-ceiling height.
        wall_m: Thickness of walls between rooms.
        ring: Room indices in the order a loop visits them, with the door used to leave each.
    """

    rooms: list[Room]
    doors: list[Door]
    height: float
    wall_m: float
    ring: list[tuple[int, int]] = field(default_factory=list)


def room_layout(rng: np.random.Generator) -> Layout:
    """One closed room of 5-8 m x 4-6 m x 2.6-3.0 m."""
    dx, dy = rng.uniform(5.0, 8.0), rng.uniform(4.0, 6.0)
    return Layout([Room(0.0, 0.0, dx, dy)], [], float(rng.uniform(2.6, 3.0)), 0.1)


def apartment_layout(rng: np.random.Generator) -> Layout:
    """Four rooms on a 2x2 grid; doors join 0-1, 1-2, 2-3 and 3-0 (a ring around the middle).

    Room order: 0 = (west, south), 1 = (east, south), 2 = (east, north), 3 = (west, north).
    """
    t = 0.1
    w0, w1 = rng.uniform(4.0, 6.0, 2)
    h0, h1 = rng.uniform(3.6, 5.5, 2)
    height = float(rng.uniform(2.6, 3.0))
    c, r = w0 + t / 2, h0 + t / 2  # mid-planes of the two interior walls
    X, Y = w0 + t + w1, h0 + t + h1
    rooms = [
        Room(0.0, 0.0, c - t / 2, r - t / 2),
        Room(c + t / 2, 0.0, X, r - t / 2),
        Room(c + t / 2, r + t / 2, X, Y),
        Room(0.0, r + t / 2, c - t / 2, Y),
    ]

    def door(axis: int, at: float, lo: float, hi: float) -> Door:
        width = float(rng.uniform(0.9, 1.2))
        m = float(rng.uniform(lo + 0.7 + width / 2, hi - 0.7 - width / 2))
        return Door(axis, at, m - width / 2, m + width / 2, float(rng.uniform(2.0, 2.2)))

    doors = [
        door(0, c, 0.0, r - t / 2),  # 0 <-> 1, wall x = c, south half
        door(1, r, c + t / 2, X),  # 1 <-> 2, wall y = r, east half
        door(0, c, r + t / 2, Y),  # 2 <-> 3, wall x = c, north half
        door(1, r, 0.0, c - t / 2),  # 3 <-> 0, wall y = r, west half
    ]
    return Layout(rooms, doors, height, t, ring=[(0, 0), (1, 1), (2, 2), (3, 3)])


def _door(rng: np.random.Generator, axis: int, at: float, lo: float, hi: float, margin: float):
    width = float(rng.uniform(0.9, 1.0))
    m = float(rng.uniform(lo + margin + width / 2, hi - margin - width / 2))
    return Door(axis, at, m - width / 2, m + width / 2, float(rng.uniform(2.0, 2.2)))


def two_room_layout(rng: np.random.Generator) -> Layout:
    """Two small rooms side by side (3-3.8 m wide, 4.2-5 m deep) and two doors in the shared
    wall, one in its south half and one in its north half: the smallest ring of rooms.

    Room order: 0 = west, 1 = east; door 0 (south) leads 0 -> 1, door 1 (north) leads back.
    """
    t = 0.1
    w0, w1 = rng.uniform(3.0, 3.8, 2)
    depth = float(rng.uniform(4.2, 5.0))
    height = float(rng.uniform(2.5, 2.7))
    c = w0 + t / 2
    rooms = [Room(0.0, 0.0, c - t / 2, depth), Room(c + t / 2, 0.0, c + t / 2 + w1, depth)]
    doors = [
        _door(rng, 0, c, 0.0, depth / 2, 0.3),
        _door(rng, 0, c, depth / 2, depth, 0.3),
    ]
    return Layout(rooms, doors, height, t, ring=[(0, 0), (1, 1)])


def three_room_layout(rng: np.random.Generator) -> Layout:
    """Two small rooms (3-3.8 x 3-3.6 m) in the south and one long room across the north,
    joined in a ring by three doors: 0 <-> 1 (wall x = c), 1 <-> 2 and 2 <-> 0 (wall y = r).

    Room order: 0 = (west, south), 1 = (east, south), 2 = north.
    """
    t = 0.1
    w0, w1 = rng.uniform(3.0, 3.8, 2)
    h0, h1 = rng.uniform(3.0, 3.6, 2)
    height = float(rng.uniform(2.5, 2.7))
    c, r = w0 + t / 2, h0 + t / 2
    X, Y = w0 + t + w1, h0 + t + h1
    rooms = [
        Room(0.0, 0.0, c - t / 2, r - t / 2),
        Room(c + t / 2, 0.0, X, r - t / 2),
        Room(0.0, r + t / 2, X, Y),
    ]
    doors = [
        _door(rng, 0, c, 0.0, r - t / 2, 0.5),
        _door(rng, 1, r, c + t / 2, X, 0.5),
        _door(rng, 1, r, 0.0, c - t / 2, 0.5),
    ]
    return Layout(rooms, doors, height, t, ring=[(0, 0), (1, 1), (2, 2)])
