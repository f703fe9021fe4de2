"""Keeping the prior consistent with the pose graph: stale fields are fused again.

A graph update moves every field rigidly with its parent keyframe, and with it everything fused
into the field's grid. Data fused from a keyframe that moved *relative to the field* (a loop
closure corrects the drift between the first visit and a revisit) is then in the wrong place.
Each slot remembers where every contributing camera was in the field's frame (``T_F_C``); a
field whose contributors moved by more than ``prior.refuse_tolerance_m`` at its rim is *stale*
and is fused again from scratch from its contributors at their current poses. That is local
re-integration of the few fields that need it, in the background, while the map already stands
where the graph says; the network's residual keeps training meanwhile.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import torch

from ngm_service.core.geometry import invert_se3_np
from ngm_service.core.types import Intrinsics
from ngm_service.map.prior import FieldPrior
from ngm_service.map.prior_fusion import fuse_keyframe


@dataclass(frozen=True)
class StoredView:
    """A stored keyframe as fusion needs it (current pose)."""

    T_W_C: np.ndarray
    intrinsics: Intrinsics
    depth_m: np.ndarray
    rgb: np.ndarray


ViewFn = Callable[[int], StoredView | None]
"""keyframe id -> its stored view, or None when it is no longer stored."""


def rim_motion_m(T_F_C_old: np.ndarray, T_F_C_new: np.ndarray, radius_m: float) -> np.ndarray:
    """Largest displacement within radius r of fused data when ``T_F_C`` changes: for
    ``D = T_new T_old^-1``, ``|t_D| + r * 2 sin(angle(R_D) / 2)`` (batched ``[..., 4, 4]``)."""
    D = T_F_C_new @ invert_se3_np(T_F_C_old)
    cos = np.clip((np.trace(D[..., :3, :3], axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    chord = 2.0 * np.sin(np.arccos(cos) / 2.0)
    return np.linalg.norm(D[..., :3, 3], axis=-1) + radius_m * chord


def stale_slots(
    prior: FieldPrior,
    T_W_F: torch.Tensor,
    keyframe_poses: dict[int, np.ndarray],
    tolerance_m: float,
) -> list[int]:
    """Slots whose grid holds data from a keyframe that moved relative to the field.

    Args:
        prior: The bank's prior (its ``contributors``).
        T_W_F: ``[C, 4, 4]`` current field poses (the bank's).
        keyframe_poses: Current ``T_W_C`` of every known keyframe.
        tolerance_m: Allowed rim motion (``rim_motion_m``).

    Returns:
        Stale slots, ascending.
    """
    slots, olds, news = [], [], []
    T_F_W = invert_se3_np(T_W_F.detach().cpu().double().numpy())
    for slot, kfs in prior.contributors.items():
        for kid, T_old in kfs.items():
            T_W_C = keyframe_poses.get(kid)
            if T_W_C is None:
                continue
            slots.append(slot)
            olds.append(T_old)
            news.append(T_F_W[slot] @ T_W_C)
    if not slots:
        return []
    moved = rim_motion_m(np.stack(olds), np.stack(news), prior.radius_m) > tolerance_m
    return sorted({s for s, m in zip(slots, moved, strict=True) if m})


def refuse_slot(
    prior: FieldPrior,
    slot: int,
    T_W_F: torch.Tensor,
    views: ViewFn,
    truncation_m: float,
    depth_range_m: tuple[float, float],
) -> int:
    """Clear one slot's grid and fuse its contributors again at their current poses.

    Returns:
        Keyframes fused (contributors no longer stored are dropped).
    """
    return refuse_slots(prior, [slot], T_W_F, views, truncation_m, depth_range_m)


def refuse_slots(
    prior: FieldPrior,
    slots: Iterable[int],
    T_W_F: torch.Tensor,
    views: ViewFn,
    truncation_m: float,
    depth_range_m: tuple[float, float],
) -> int:
    """Clear some slots' grids and fuse their contributors again at their current poses,
    keyframe by keyframe: each stored view is read once and fused into every one of the slots
    it contributed to in one kernel call (after a loop closure nearly every field is stale,
    and neighbouring fields share most of their keyframes).

    Returns:
        (slot, keyframe) fusions done (contributors no longer stored are dropped).
    """
    slots = [int(s) for s in dict.fromkeys(slots)]
    by_keyframe: dict[int, list[int]] = {}
    for s in slots:
        for kid in prior.contributors.get(s, {}):
            by_keyframe.setdefault(int(kid), []).append(s)
    if slots:
        prior.clear(torch.tensor(slots))
    done = 0
    for kid in sorted(by_keyframe):
        done += len(by_keyframe[kid]) * fuse_views(
            prior, by_keyframe[kid], T_W_F, [kid], views, truncation_m, depth_range_m
        )
    return done


def fuse_views(
    prior: FieldPrior,
    slots: list[int],
    T_W_F: torch.Tensor,
    keyframe_ids: Iterable[int],
    views: ViewFn,
    truncation_m: float,
    depth_range_m: tuple[float, float],
) -> int:
    """Fuse stored keyframes into some slots (e.g. a new field's warm start); returns the
    keyframes fused."""
    done = 0
    idx = torch.tensor(slots, dtype=torch.long)
    poses = T_W_F[idx.to(T_W_F.device)]
    for kid in keyframe_ids:
        view = views(int(kid))
        if view is None:
            continue
        fuse_keyframe(
            prior, idx, poses, view.T_W_C, view.intrinsics, view.depth_m, view.rgb,
            truncation_m, depth_range_m, int(kid),
        )  # fmt: skip
        done += 1
    return done
