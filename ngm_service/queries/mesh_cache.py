"""What a mesh keeps between extractions: its blocks, what changed since, and the weld.

A block's triangles come from marching cubes on the fields' priors (``mesh_prior``); its
vertices are then refined onto prior + network and coloured (``mesh_weld.finish_blocks``). So
what a change of the map costs depends on what changed:

* a field's *geometry* (its prior fused into, repaired, the field added, moved or removed):
  the blocks within its reach are marched again (``MeshCache.mark_dirty``);
* only its *network* (training steps): the blocks within reach keep their triangles and are
  refined and coloured again (``MeshCache.mark_trained``), which is the network evaluated at
  their vertices, a third of what marching them costs;
* nothing near a block: it is reused as it is.

Every block remembers the map version at which its content last changed, and the cache the
blocks it dropped, so that a client can ask for what changed since a version (a viewer's
changed-region mesh). The weld is kept too: while no block's triangles changed, the welded
mesh keeps its topology and only picks up the new vertex offsets and colours.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from typing import Any

import numpy as np

_GEOMETRY_IDS = itertools.count(1)
REMOVED_KEPT = 65536
"""Dropped blocks remembered for changed-region requests (the oldest forgotten first)."""


def new_geometry_id() -> int:
    """A process-unique id for a block's freshly marched triangles (``Block.geometry``)."""
    return next(_GEOMETRY_IDS)


@dataclass
class MeshStats:
    """What the last extraction did (for tests, logs and benchmarks)."""

    candidate_blocks: int = 0
    computed_blocks: int = 0
    refined_blocks: int = 0
    reused_blocks: int = 0
    surface_blocks: int = 0
    coarse_points: int = 0
    fine_points: int = 0
    setup_s: float = 0.0
    """Candidate blocks and the cache check."""
    evaluate_s: float = 0.0
    """Field evaluation: the prior's or the blend's volumes, the vertices' refinement and
    colours."""
    march_s: float = 0.0
    """Marching cubes."""
    weld_s: float = 0.0
    """Welding the blocks (and cropping)."""

    def timings(self) -> dict[str, float]:
        """The stage times, seconds."""
        return {
            "setup_s": self.setup_s,
            "evaluate_s": self.evaluate_s,
            "march_s": self.march_s,
            "weld_s": self.weld_s,
        }


@dataclass
class WeldPlan:
    """The weld of one set of block geometries: which block vertex each welded vertex is
    (``first``, into the concatenation of the blocks' vertices), the welded faces, and the
    block each face came from (``face_block``: index into the welded blocks with faces)."""

    geometry: tuple[int, ...]
    verts_idx: np.ndarray
    faces: np.ndarray
    first: np.ndarray
    face_block: np.ndarray


@dataclass
class MeshCache:
    """Per-block results of previous extractions and the fields changed since.

    Call ``mark_dirty`` with every field whose geometry changed (added, moved, removed, its
    prior fused into or repaired) and ``mark_trained`` with every field that only trained;
    the next extraction marches again the blocks within reach of the first (old and new
    positions) and refines again those within reach of the second.
    """

    blocks: dict[tuple[int, int, int], Any] = field(default_factory=dict)
    dirty: set[int] = field(default_factory=set)
    trained: dict[int, int] = field(default_factory=dict)
    """Field -> training steps since the blocks within its reach were last refined."""
    boxes: list[np.ndarray] = field(default_factory=list)
    """World boxes ``[k, 2, 3]`` (min, max) where a prior's values changed (fusion)."""
    centers_W: dict[int, np.ndarray] = field(default_factory=dict)
    key: tuple | None = None
    last_stats: MeshStats = field(default_factory=MeshStats)
    changed_at: dict[tuple[int, int, int], int] = field(default_factory=dict)
    """Block -> the map version at which its content last changed."""
    removed_at: dict[tuple[int, int, int], int] = field(default_factory=dict)
    """Dropped block -> the map version it was dropped at (at most ``REMOVED_KEPT``)."""
    weld_plan: WeldPlan | None = None
    cleared_at: int = 0
    """Map version of the last ``clear`` (nothing older can be asked for)."""

    def mark_dirty(self, field_ids: Any) -> None:
        """Record fields whose geometry (prior, pose, existence) changed."""
        self.dirty.update(int(i) for i in np.asarray(field_ids).reshape(-1))

    def mark_trained(self, field_ids: Any) -> None:
        """Record one training step of each field (its network changed, its prior did not)."""
        for i in np.asarray(field_ids).reshape(-1):
            self.trained[int(i)] = self.trained.get(int(i), 0) + 1

    def mark_boxes(self, boxes: np.ndarray) -> None:
        """Record world boxes ``[k, 2, 3]`` where priors changed (a keyframe fused): the
        blocks that meet them are marched again, nothing else."""
        if len(boxes):
            self.boxes.append(np.asarray(boxes, np.float64).reshape(-1, 2, 3))

    def clear(self, version: int = 0) -> None:
        """Forget every block (the next extraction recomputes all)."""
        self.blocks.clear()
        self.dirty.clear()
        self.trained.clear()
        self.boxes.clear()
        self.centers_W.clear()
        self.changed_at.clear()
        self.removed_at.clear()
        self.weld_plan = None
        self.key = None
        self.cleared_at = version

    def take_changes(self, refine_steps: int = 1) -> tuple[set[int], set[int], np.ndarray]:
        """The fields marked dirty since the last call, those that trained ``refine_steps``
        steps or more since their blocks were refined (not the dirty ones), and the changed
        boxes ``[k, 2, 3]``; what is returned is cleared (fields with fewer steps wait)."""
        dirty = self.dirty
        trained = {f for f, n in self.trained.items() if n >= refine_steps} - dirty
        for f in trained | dirty:
            self.trained.pop(f, None)
        boxes = np.concatenate(self.boxes) if self.boxes else np.zeros((0, 2, 3))
        self.dirty, self.boxes = set(), []
        return dirty, trained, boxes

    def store(self, blocks: dict, changed: set, version: int) -> None:
        """Keep ``blocks`` as the cache's, those in ``changed`` as changed at ``version``, and
        those no longer there as dropped then."""
        for k in self.blocks.keys() - blocks.keys():
            self.removed_at[k] = version
            self.changed_at.pop(k, None)
        for k in changed:
            self.changed_at[k] = version
            self.removed_at.pop(k, None)
        while len(self.removed_at) > REMOVED_KEPT:
            self.removed_at.pop(next(iter(self.removed_at)))
        self.blocks = blocks

    def changed_since(self, version: int) -> tuple[list, list] | None:
        """Blocks whose content changed after map version ``version``, and blocks dropped
        since; None when the cache cannot tell (it was cleared after that version, or
        dropped blocks were forgotten)."""
        if version < self.cleared_at or (
            len(self.removed_at) >= REMOVED_KEPT
            and min(self.removed_at.values(), default=version + 1) > version
        ):
            return None
        changed = [k for k, v in self.changed_at.items() if v > version and k in self.blocks]
        gone = [k for k, v in self.removed_at.items() if v > version]
        return changed, gone
