"""Anchoring of fields to the pose graph: each field keeps its pose relative to a parent keyframe.

The relative poses ``T_K_F`` are kept in float64 and world poses are recomputed from them as
``T_W_F = T_W_K(new) T_K_F``, which equals ``T_W_K(new) T_W_K(old)^-1 T_W_F`` but does not
accumulate float32 round-off over thousands of graph updates.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.errors import InvalidInput
from ngm_service.core.geometry import invert_se3_np, sphere_directions, sphere_visibility
from ngm_service.core.types import Intrinsics
from ngm_service.map.field_bank import FieldBank

VISIBILITY_POINTS = 20


class Anchors:
    """Mirror of the pose graph: keyframe poses and field -> parent keyframe.

    Args:
        bank: The field bank whose ``parent`` and ``T_W_F`` this keeps consistent.
        rule: ``closest`` (paper: closest keyframe that observes the field with valid depth)
            or ``creator`` (research code: the creating keyframe, re-parented only on removal).
    """

    def __init__(self, bank: FieldBank, rule: Literal["closest", "creator"] = "closest"):
        self.bank = bank
        self.rule = rule
        self._poses: dict[int, np.ndarray] = {}
        self._T_K_F = np.tile(np.eye(4), (bank.capacity, 1, 1))
        self._serial = np.full(bank.capacity, -1, np.int64)  # bank serial at attach time

    # ------------------------------------------------------------------ keyframes
    def keyframe_ids(self) -> list[int]:
        """Ids of the known keyframes (ascending)."""
        return sorted(self._poses)

    def keyframe_pose(self, keyframe_id: int) -> np.ndarray:
        """Current float64 ``T_W_K`` of a keyframe."""
        return self._poses[int(keyframe_id)].copy()

    def add_keyframe(
        self,
        keyframe_id: int,
        T_W_C: np.ndarray,
        depth_m: np.ndarray | None = None,
        intrinsics: Intrinsics | None = None,
    ) -> Tensor:
        """Register a keyframe; with its depth, adopt the fields it observes if it is closer.

        Args:
            keyframe_id: Id of the keyframe.
            T_W_C: ``[4, 4]`` camera-to-world pose.
            depth_m: Optional ``[H, W]`` z-depth (0 = missing), for the ``closest`` rule.
            intrinsics: Camera of ``depth_m``.

        Returns:
            ``[m]`` long ids of fields re-parented to this keyframe (poses unchanged).
        """
        T = np.asarray(T_W_C, np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise InvalidInput("T_W_C must be a finite 4x4 matrix")
        self._sync()
        self._poses[int(keyframe_id)] = T.copy()
        if self.rule != "closest" or depth_m is None or intrinsics is None:
            return torch.zeros(0, dtype=torch.long)
        seen = self.observed_by(T, depth_m, intrinsics)
        return self.observe(int(keyframe_id), seen)

    def observed_by(self, T_W_C: np.ndarray, depth_m: np.ndarray, intrinsics: Intrinsics) -> Tensor:
        """Alive fields whose sphere one depth image sees (same test as training)."""
        ids = self.bank.alive_ids().cpu()
        if ids.numel() == 0:
            return ids
        depth = torch.as_tensor(np.asarray(depth_m, np.float32))
        depth = torch.where(
            (depth > self.bank.cfg.min_depth_m) & (depth <= self.bank.cfg.max_depth_m), depth, 0
        )
        intr = torch.tensor([[intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy]])
        dirs = sphere_directions(VISIBILITY_POINTS, torch.Generator().manual_seed(0))
        vis, *_ = sphere_visibility(
            self.bank.centers_W()[ids].cpu(),
            self.bank.radius_m,
            dirs,
            torch.as_tensor(T_W_C, dtype=torch.float32)[None],
            intr,
            depth.shape,
            lambda k, v, u: depth[v, u],
        )
        return ids[vis[:, 0]]

    def observe(self, keyframe_id: int, field_ids: Tensor | Sequence[int]) -> Tensor:
        """Closest rule: make ``keyframe_id`` the parent of those observed fields it is closer to.

        Args:
            keyframe_id: A known keyframe that observes ``field_ids`` with valid depth.
            field_ids: Candidate fields.

        Returns:
            ``[m]`` ids that changed parent.
        """
        ids = torch.as_tensor(field_ids, dtype=torch.long).cpu()
        if ids.numel() == 0 or self.rule != "closest":
            return torch.zeros(0, dtype=torch.long)
        self._sync()
        c = self.bank.centers_W()[ids].cpu().double().numpy()
        d_new = np.linalg.norm(c - self._poses[keyframe_id][:3, 3], axis=1)
        par = self.bank.parent[ids].cpu().numpy()
        d_old = np.array(
            [
                np.linalg.norm(c[i] - self._poses[p][:3, 3]) if p in self._poses else np.inf
                for i, p in enumerate(par)
            ]
        )
        better = ids[torch.from_numpy((d_new < d_old) & (par != keyframe_id))]
        self.reparent(better, keyframe_id)
        return better

    # ---------------------------------------------------------------- fields
    def attach(self, field_ids: Tensor | Sequence[int]) -> None:
        """Record the current pose of fields relative to their (bank) parent."""
        ids = torch.as_tensor(field_ids, dtype=torch.long).cpu().numpy()
        if ids.size == 0:
            return
        self._ensure_capacity()
        T_W_F = self.bank.T_W_F[ids].cpu().double().numpy()
        par = self.bank.parent[ids].cpu().numpy()
        for j, (i, p) in enumerate(zip(ids, par, strict=True)):
            T_W_K = self._poses.get(int(p))
            self._T_K_F[i] = T_W_F[j] if T_W_K is None else invert_se3_np(T_W_K) @ T_W_F[j]
        self._serial[ids] = self.bank.serial[ids].cpu().numpy()

    def reparent(
        self, field_ids: Tensor | Sequence[int], keyframe_ids: int | Sequence[int]
    ) -> None:
        """Anchor fields to new parents without moving them."""
        ids = torch.as_tensor(field_ids, dtype=torch.long)
        if ids.numel() == 0:
            return
        kf = torch.as_tensor(keyframe_ids, dtype=torch.long).expand(ids.shape)
        self.bank.parent[ids.to(self.bank.device)] = kf.to(self.bank.device)
        self.attach(ids)

    def _ensure_capacity(self) -> None:
        n = self.bank.capacity - self._T_K_F.shape[0]
        if n > 0:
            self._T_K_F = np.concatenate([self._T_K_F, np.tile(np.eye(4), (n, 1, 1))])
            self._serial = np.concatenate([self._serial, np.full(n, -1, np.int64)])

    def _sync(self) -> None:
        """Attach fields added to the bank since the last call (or whose slot was reused)."""
        self._ensure_capacity()
        serial = self.bank.serial.cpu().numpy()
        stale = np.nonzero(self.bank.alive.cpu().numpy() & (serial != self._serial))[0]
        if stale.size:
            self.attach(torch.from_numpy(stale))

    # ------------------------------------------------------------- graph updates
    def apply_graph_update(
        self, poses_W_C: dict[int, np.ndarray], removed: Sequence[int] = ()
    ) -> Tensor:
        """Move every field rigidly with its parent, then handle removed keyframes.

        Args:
            poses_W_C: keyframe id -> new ``T_W_K`` (unknown ids are ignored).
            removed: Keyframe ids deleted by the back-end; their fields are re-parented
                (closest surviving keyframe, or the research code's id rule for ``creator``).

        Returns:
            ``[m]`` long ids of the fields whose world pose changed.
        """
        self._sync()
        moved_kf = []
        for k, T in poses_W_C.items():
            if int(k) not in self._poses:
                continue
            T = np.asarray(T, np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise InvalidInput(f"pose of keyframe {k} must be a finite 4x4 matrix")
            if not np.array_equal(T, self._poses[int(k)]):
                self._poses[int(k)] = T.copy()
                moved_kf.append(int(k))
        moved = self._propagate(moved_kf)
        gone = [int(k) for k in removed if int(k) in self._poses]
        if gone:
            self._remove(gone)
        return moved

    def _propagate(self, keyframe_ids: list[int]) -> Tensor:
        """One batched recomposition ``T_W_F = T_W_K T_K_F`` for fields of these keyframes."""
        if not keyframe_ids:
            return torch.zeros(0, dtype=torch.long)
        alive = self.bank.alive.cpu().numpy()
        par = self.bank.parent.cpu().numpy()
        ids = np.nonzero(alive & np.isin(par, keyframe_ids))[0]
        if ids.size == 0:
            return torch.zeros(0, dtype=torch.long)
        T_W_F = self._pose_table(par[ids]) @ self._T_K_F[ids]
        ids_t = torch.from_numpy(ids)
        self.bank.set_poses(ids_t, torch.from_numpy(T_W_F).float())
        return ids_t

    def _pose_table(self, parents: np.ndarray) -> np.ndarray:
        keys = np.array(sorted(self._poses))
        table = np.stack([self._poses[int(k)] for k in keys])
        return table[np.searchsorted(keys, parents)]

    def _remove(self, gone: list[int]) -> None:
        old_ids = sorted(self._poses)
        for k in gone:
            del self._poses[k]
        alive = self.bank.alive.cpu().numpy()
        par = self.bank.parent.cpu().numpy()
        orphans = np.nonzero(alive & np.isin(par, gone))[0]
        if orphans.size == 0:
            return
        survivors = np.array(sorted(self._poses))
        if survivors.size == 0:
            self.reparent(torch.from_numpy(orphans), -1)  # anchored to the world until a KF
            return
        if self.rule == "creator":
            new_par = np.array(
                [_creator_successor(int(p), survivors, old_ids) for p in par[orphans]]
            )
        else:
            c = self.bank.centers_W()[torch.from_numpy(orphans)].cpu().double().numpy()
            pos = np.stack([self._poses[int(k)][:3, 3] for k in survivors])
            d = np.linalg.norm(c[:, None] - pos[None], axis=-1)
            new_par = survivors[d.argmin(axis=1)]
        for p in np.unique(new_par):
            self.reparent(torch.from_numpy(orphans[new_par == p]), int(p))

    # --------------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Keyframe poses and relative field poses."""
        return {
            "rule": self.rule,
            "poses": {k: v.copy() for k, v in self._poses.items()},
            "T_K_F": self._T_K_F.copy(),
            "serial": self._serial.copy(),
        }

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict` (after the bank was restored)."""
        self.rule = d["rule"]
        self._poses = {int(k): np.asarray(v, np.float64) for k, v in d["poses"].items()}
        self._T_K_F = np.asarray(d["T_K_F"], np.float64).copy()
        self._serial = np.asarray(d["serial"], np.int64).copy()


def _creator_successor(removed: int, survivors: np.ndarray, old_ids: list[int]) -> int:
    """Research-code rule: smallest surviving id above the removed one, else largest below."""
    above = survivors[survivors > removed]
    if above.size and int(above[0]) in old_ids:
        return int(above[0])
    below = survivors[survivors < removed]
    return int(below[-1]) if below.size else int(above[0])
