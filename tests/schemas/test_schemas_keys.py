"""Key expressions of a map."""

from __future__ import annotations

import dataclasses

import pytest

from ngm_schemas import DEFAULT_MAP_ID, MapKeys, validate_map_id


def test_keys_of_a_map() -> None:
    keys = MapKeys("office-0_a")
    assert {
        name: getattr(keys, name)
        for name in (
            "keyframe", "graph", "frame", "sdf", "mesh", "render",
            "status", "save", "reset", "events", "alive",
        )
    } == {
        "keyframe": "ngm/office-0_a/keyframe",
        "graph": "ngm/office-0_a/graph",
        "frame": "ngm/office-0_a/frame",
        "sdf": "ngm/office-0_a/query/sdf",
        "mesh": "ngm/office-0_a/query/mesh",
        "render": "ngm/office-0_a/query/render",
        "status": "ngm/office-0_a/status",
        "save": "ngm/office-0_a/admin/save",
        "reset": "ngm/office-0_a/admin/reset",
        "events": "ngm/office-0_a/events",
        "alive": "ngm/office-0_a/alive",
    }  # fmt: skip


def test_default_map_and_frozen() -> None:
    keys = MapKeys()
    assert keys.map_id == DEFAULT_MAP_ID == "default"
    assert keys.sdf == "ngm/default/query/sdf"
    with pytest.raises(dataclasses.FrozenInstanceError):
        keys.map_id = "other"  # type: ignore[misc]


@pytest.mark.parametrize("bad", ["", "@x", "Map", "a/b", "a*", "a b", "é", "x" * 65, "ok\n", 3])
def test_invalid_map_ids(bad: object) -> None:
    with pytest.raises(ValueError, match="map_id must match"):
        validate_map_id(bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        MapKeys(bad)  # type: ignore[arg-type]


@pytest.mark.parametrize("good", ["a", "0", "robot_1-map", "x" * 64])
def test_valid_map_ids(good: str) -> None:
    assert validate_map_id(good) == good
