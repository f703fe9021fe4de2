"""Grid instantiation: coverage, one centre per cell, corrected cell centres."""

from __future__ import annotations

import math

import numpy as np
import torch

from ngm_service.map.anchoring import Anchors
from ngm_service.map.config import EncodingConfig, MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.instantiation import (
    grid_cells,
    instantiate_fields,
    new_field_centers,
    uncovered_mask,
)


def make() -> tuple[FieldBank, Anchors]:
    bank = FieldBank(MapConfig(encoding=EncodingConfig(compile="off")), "cpu")
    anchors = Anchors(bank)
    anchors.add_keyframe(0, np.eye(4))
    anchors.add_keyframe(1, np.eye(4))
    return bank, anchors


def wall_points(rng: np.random.Generator, n: int = 4000) -> np.ndarray:
    """Points on two walls and a floor of a 6 x 4 x 3 m room."""
    a = np.c_[rng.uniform(0, 6, n), np.zeros(n), rng.uniform(0, 3, n)]
    b = np.c_[np.full(n, 6.0), rng.uniform(0, 4, n), rng.uniform(0, 3, n)]
    c = np.c_[rng.uniform(0, 6, n), rng.uniform(0, 4, n), np.zeros(n)]
    return np.concatenate([a, b, c])


def test_covers_every_point_and_one_centre_per_cell() -> None:
    bank, anchors = make()
    rng = np.random.default_rng(0)
    pts = wall_points(rng)
    ids = instantiate_fields(bank, anchors, 0, torch.from_numpy(pts), np.random.default_rng(1))
    assert ids.numel() > 0
    assert (bank.parent[ids] == 0).all()
    c = bank.centers_W()[ids].double().numpy()
    d = np.linalg.norm(pts[:, None] - c[None], axis=-1).min(axis=1)
    assert d.max() <= bank.radius_m + 1e-5
    # Reconstruct the grid of this call: centres are (idx + 0.5) g - shift for one shift.
    g = 2 * bank.radius_m / math.sqrt(3)
    shift = np.random.default_rng(1).uniform(0, g, 3)
    idx = (c + shift) / g - 0.5
    np.testing.assert_allclose(idx, np.round(idx), atol=1e-5)
    cells = grid_cells(c, g, shift)
    assert len(np.unique(cells, axis=0)) == len(c)


def test_second_keyframe_adds_only_where_uncovered() -> None:
    bank, anchors = make()
    rng = np.random.default_rng(0)
    pts = wall_points(rng)
    first = instantiate_fields(bank, anchors, 0, pts, np.random.default_rng(1))
    assert instantiate_fields(bank, anchors, 1, pts, np.random.default_rng(2)).numel() == 0
    far = pts + np.array([20.0, 0, 0])
    new = instantiate_fields(bank, anchors, 1, far, np.random.default_rng(3))
    assert new.numel() == first.numel() or abs(new.numel() - first.numel()) < first.numel()
    assert (bank.parent[new] == 1).all()
    c_new = bank.centers_W()[new].double().numpy()
    assert (c_new[:, 0] > 12).all()


def test_never_a_new_centre_in_an_occupied_cell() -> None:
    centers = np.array([[0.1, 0.1, 0.1]])
    shift = np.zeros(3)
    # An uncovered point in the same cell as the existing centre gets no field.
    pts = np.array([[0.9, 0.9, 0.9], [5.0, 5.0, 5.0]])
    out = new_field_centers(pts, centers, 0.9, shift)
    g = 2 * 0.9 / math.sqrt(3)
    np.testing.assert_allclose(out, (np.floor(pts[1:] / g) + 0.5) * g)


def test_uncovered_mask_equals_brute_force_near_field_boundaries() -> None:
    """The run-wise shortcut decides exactly like a per-point distance test, also for runs that
    straddle a field's sphere and for a tail shorter than a run."""
    rng = np.random.default_rng(3)
    centers = rng.uniform(-2, 2, (7, 3))
    # raster-like runs: smooth lines of points crossing sphere boundaries, plus scattered ones
    t = np.linspace(0, 1, 4000)[:, None]
    lines = np.concatenate([a + t * (b - a) for a, b in rng.uniform(-3, 3, (5, 2, 3))])
    points = np.concatenate([lines, rng.uniform(-3, 3, (1037, 3))])
    dist = np.linalg.norm(points[:, None] - centers[None], axis=2).min(axis=1)
    want = ~(dist <= 1.0)
    assert want.any() and not want.all()
    np.testing.assert_array_equal(uncovered_mask(points, centers, 1.0), want)
