"""One multi-view training step over a subset of fields (paper §3.3 + supplementary)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext

import numpy as np
import torch
from torch import Tensor

from ngm_service.core.geometry import pixel_rays_C, sphere_directions
from ngm_service.core.protocols import KeyframeSource
from ngm_service.core.types import Intrinsics, StepReport
from ngm_service.map.config import MapConfig
from ngm_service.map.field_bank import FieldBank
from ngm_service.training.config import TrainingConfig
from ngm_service.training.keyframe_tables import KeyframeMirror
from ngm_service.training.losses import (
    LOSS_ORDER,
    batch_tensors,
    compiled_loss_vector,
    loss_constants,
    tsdf_losses,
)
from ngm_service.training.optim import MaskedAdam, leaf_params
from ngm_service.training.sampling import (
    RayBatch,
    choose_fields,
    sample_fields,
    sample_rays,
    visible_fields,
)

logger = logging.getLogger(__name__)

LOSS_NAMES = LOSS_ORDER
WriteGuard = Callable[[], AbstractContextManager]
"""Makes the context held while a step writes the bank (``engine.map_lock.MapLock.write``)."""


class Trainer:
    """Samples fields, rays and points, renders, and updates the sampled fields' rows.

    Args:
        bank: The field bank (also holds the Adam moments and per-field step counts).
        map_cfg: Map settings (tau, eta, depth range).
        cfg: Training settings.
        device: Where sampling runs; defaults to the bank's device.
    """

    def __init__(
        self,
        bank: FieldBank,
        map_cfg: MapConfig,
        cfg: TrainingConfig,
        device: torch.device | str | None = None,
    ) -> None:
        self.bank = bank
        self.map_cfg = map_cfg
        self.cfg = cfg
        self.device = torch.device(device) if device is not None else bank.device
        self.generator = torch.Generator(device=self.device).manual_seed(cfg.seed)
        self.optimizer = MaskedAdam(
            cfg.learning_rate, tuple(cfg.adam_betas), cfg.adam_eps, cfg.weight_decay
        )
        self.steps = 0
        self.last_batch: RayBatch | None = None
        self._keyframes = KeyframeMirror(self.device)
        self._sets: tuple | None = None  # _field_sets cache: (bank key, observed ids, value)
        enc = bank.cfg.encoding
        self._losses = compiled_loss_vector(
            loss_constants(cfg, bank.truncation_m, map_cfg.geometry_factor),
            enabled=enc.compile != "off",
            background=enc.compile_background,
        )

    @property
    def points_per_step(self) -> int:
        """Sample points of a full step (fixed by the configuration)."""
        c = self.cfg
        return c.fields_per_step * c.rays_per_field * (c.uniform_samples + c.depth_samples)

    def sample(self, source: KeyframeSource, observed_field_ids: Tensor | None = None):
        """Fields and rays of the next step, or None when nothing can be trained.

        Fixed shapes from end to end, on the bank's device: the keyframes come from a device
        mirror (:class:`KeyframeMirror`), the field draw is ``topk`` over the bank's slots;
        only a change of the bank, the keyframes or the observed set costs host round trips.
        """
        n_alive, observed, n_observed = self._field_sets(observed_field_ids)
        if n_alive == 0 or len(source) == 0:
            return None
        c = self.cfg
        depth_range = (self.map_cfg.min_depth_m, self.map_cfg.max_depth_m)
        tables = self._keyframes.tables(source)
        dirs = sphere_directions(c.visibility_points, self.generator)
        # Twice the candidates, so that fields no keyframe sees are replaced by visible ones.
        draw = sample_fields(
            self.bank.alive,
            observed,
            n_observed,
            c.fields_per_step,
            c.observed_fraction,
            self.generator,
            2,
        )
        centers = self.bank.centers_W()
        vis = visible_fields(
            centers.index_select(0, draw.slots), tables, self.bank.radius_m, dirs, depth_range
        )
        ids, valid = choose_fields(draw, vis, c.fields_per_step)
        batch = sample_rays(
            ids,
            valid,
            centers.index_select(0, ids),
            tables,
            c.rays_per_field,
            c.uniform_samples,
            c.depth_samples,
            self.bank.radius_m,
            self.bank.truncation_m,
            depth_range,
            self.generator,
            dirs,
        )
        batch.distinct = draw.slots.shape[0] >= c.fields_per_step
        return batch

    def _field_sets(self, observed_ids: Tensor | None) -> tuple[int, Tensor | None, int]:
        """``(live fields, observed mask [C] on the device, live observed fields)``, worked
        out on the host once per change of the bank or of the observed set."""
        bank_key = (self.bank.version, self.bank.capacity)
        cached = self._sets
        if cached is not None and cached[0] == bank_key and cached[1] is observed_ids:
            return cached[2]
        alive = self.bank.alive
        observed, n_observed = None, 0
        if observed_ids is not None and observed_ids.numel():
            observed = torch.zeros_like(alive)
            observed[observed_ids.to(alive.device)] = True
            observed &= alive
            n_observed = int(observed.sum())
        value = (self.bank.alive_count(), observed, n_observed)
        self._sets = (bank_key, observed_ids, value)
        return value

    def step(
        self,
        source: KeyframeSource,
        observed_field_ids: Tensor | None = None,
        guard: WriteGuard | None = None,
    ) -> StepReport:
        """One training step.

        Args:
            source: Keyframes with their current poses.
            observed_field_ids: Fields seen in the current frame (sampled preferentially).
            guard: Held around the write-back of the updated rows only (the map may be read
                concurrently by queries during sampling, forward and backward).

        Returns:
            Touched field ids, the weighted losses (floats) and the number of points.
        """
        batch = self.sample(source, observed_field_ids)
        if batch is None:
            return StepReport(touched_field_ids=(), losses={}, points=0)
        return self.step_on(batch, guard)

    def step_on(self, batch: RayBatch, guard: WriteGuard | None = None) -> StepReport:
        """Forward, backward and optimizer update on a given batch (fixed-batch tests use it).

        The rows that are not ``field_valid`` are written back unchanged; the report is the
        step's one read-back from the device (losses, rows and their validity together).
        """
        B, R, S = batch.l_s.shape
        leaves = leaf_params(self.bank, batch.field_ids)
        out = self.bank.forward(batch.field_ids, batch.p_W, leaves).reshape(B, R, S, 4)
        losses = self._losses(out, *batch_tensors(batch))  # [5] in LOSS_NAMES order
        losses[-1].backward()
        with (guard or nullcontext)():
            self.optimizer.step(
                self.bank, batch.field_ids, leaves, batch.field_valid, distinct=batch.distinct
            )
        self.steps += 1
        self.last_batch = batch
        host = torch.cat(
            [losses.detach().double(), batch.field_ids.double(), batch.field_valid.double()]
        ).tolist()
        L = len(LOSS_NAMES)
        values, ids, valid = host[:L], host[L : L + B], host[L + B :]
        if not any(valid):
            return StepReport(touched_field_ids=(), losses={}, points=0)
        touched = tuple(sorted({int(i) for i, ok in zip(ids, valid, strict=True) if ok}))
        return StepReport(
            touched_field_ids=touched,
            losses=dict(zip(LOSS_NAMES, values, strict=True)),
            points=B * R * S,
        )

    def warm_up(self) -> None:
        """Start the background compiles of the training step for its batch shape now (not at
        the first keyframe), on a synthetic batch through free slot 0; nothing is updated
        (parameters, moments, step counts and the sampler's generator stay as they are)."""
        if self.bank.cfg.encoding.compile == "off":
            return
        c, dev = self.cfg, self.device
        B, R, S = c.fields_per_step, c.rays_per_field, c.uniform_samples + c.depth_samples
        ids = torch.zeros(B, dtype=torch.long, device=self.bank.device)
        r = self.bank.radius_m
        near = torch.full((B, R), 0.1, device=dev)
        far = torch.full((B, R), 0.1 + 2 * r, device=dev)
        l_s = torch.linspace(0.1, 0.1 + 2 * r, S, device=dev).expand(B, R, S).contiguous()
        centre = self.bank.centers_W()[0].to(dev)
        p_W = (centre + torch.linspace(-r, r, R * S, device=dev)[:, None]).expand(B, R * S, 3)
        batch = RayBatch(
            field_ids=ids,
            field_valid=torch.ones(B, dtype=torch.bool, device=dev),
            ray_valid=torch.ones(B, R, dtype=torch.bool, device=dev),
            near=near,
            far=far,
            l_obs=torch.full((B, R), r, device=dev),
            z_per_l=torch.ones(B, R, device=dev),
            rgb=torch.full((B, R, 3), 0.5, device=dev),
            l_s=l_s,
            p_W=p_W.contiguous(),
        )
        leaves = leaf_params(self.bank, ids)
        out = self.bank.forward(ids, batch.p_W, leaves).reshape(B, R, S, 4)
        self._losses(out, *batch_tensors(batch))  # starts the compiles; the result is dropped

    def compiling_kernels(self) -> list[str]:
        """Names of the torch kernels of the step and of queries that compile now."""
        names = self.bank.encoding.compiling_kernels()
        if self._losses.compiling():
            names.append("training losses (torch.compile)")
        return names

    def wait_compiled(self, timeout_s: float | None = None) -> None:
        """Block until background compiles (encoding, losses) have finished (benchmarks)."""
        self.bank.encoding.wait_compiled(timeout_s)
        self._losses.wait(timeout_s)

    @torch.no_grad()
    def evaluate(self, batch: RayBatch) -> dict[str, float]:
        """Losses of the current parameters on a batch, without updating anything."""
        B, R, S = batch.l_s.shape
        out = self.bank.forward(batch.field_ids, batch.p_W).reshape(B, R, S, 4)
        losses = tsdf_losses(
            out, batch, self.cfg, self.bank.truncation_m, self.map_cfg.geometry_factor
        )
        return {k: float(v) for k, v in losses.items()}

    def on_fields_added(self, ids: Tensor) -> None:
        """No-op: the bank zeroes the moments and step counts of new fields."""

    def on_fields_removed(self, ids: Tensor) -> None:
        """No-op: the bank frees the rows (reinitialised on reuse)."""

    def state_dict(self) -> dict:
        """Sampler state (the optimizer state lives in the bank)."""
        return {"steps": self.steps, "generator": self.generator.get_state()}

    def load_state_dict(self, d: dict) -> None:
        """Restore from :meth:`state_dict`. A generator state of another device's layout (a
        map written on CPU restored on CUDA, or back: 5,056 vs 16 bytes) cannot be set; the
        sampler is then reseeded from the saved step count, with a warning: only which rays
        are drawn next differs, the map itself is restored exactly."""
        self.steps = int(d["steps"])
        try:
            self.generator.set_state(d["generator"])
        except RuntimeError as exc:
            seed = self.cfg.seed + self.steps
            logger.warning(
                "sampler state of another device layout (%s); reseeded with %d", exc, seed
            )
            self.generator.manual_seed(seed)


def observed_fields(
    bank: FieldBank,
    T_W_C: np.ndarray,
    depth_m: np.ndarray,
    intrinsics: Intrinsics,
    n_pixels: int = 500,
    depth_range_m: tuple[float, float] | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Fields seen in a frame: a camera-to-point segment of a valid pixel passes within r.

    Args:
        bank: Field bank.
        T_W_C: ``[4, 4]`` pose of the frame.
        depth_m: ``[H, W]`` z-depth (0 = missing).
        intrinsics: Camera of the frame.
        n_pixels: Random valid pixels tested (digest §10.1 uses 500).
        depth_range_m: Valid depth range; defaults to the bank's map config.
        generator: CPU generator for the pixel draw.

    Returns:
        ``[m]`` long ids of observed fields (ascending), on the bank's device.
    """
    lo, hi = depth_range_m or (bank.cfg.min_depth_m, bank.cfg.max_depth_m)
    ids = bank.alive_ids()
    depth = torch.as_tensor(np.asarray(depth_m, np.float32))
    valid = torch.nonzero(((depth > lo) & (depth <= hi)).reshape(-1), as_tuple=True)[0]
    if ids.numel() == 0 or valid.numel() == 0:
        return torch.zeros(0, dtype=torch.long, device=bank.device)
    # with replacement: a full permutation of ~300k pixels costs more than the rest together
    pick = valid[torch.randint(0, valid.numel(), (n_pixels,), generator=generator)]
    W = depth.shape[1]
    v, u = (pick // W).float(), (pick % W).float()
    intr = torch.tensor([intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy])
    T = torch.as_tensor(np.asarray(T_W_C), dtype=torch.float32)
    p_W = (pixel_rays_C(u, v, intr) * depth.reshape(-1)[pick, None]) @ T[:3, :3].T + T[:3, 3]
    o_W = T[:3, 3]
    c = bank.centers_W()[ids].cpu()  # [F, 3]
    seg = p_W - o_W  # [P, 3]
    t = ((c[None] - o_W) * seg[:, None]).sum(-1) / (seg * seg).sum(-1, keepdim=True)
    closest = o_W + t.clamp(0, 1)[..., None] * seg[:, None]  # [P, F, 3]
    near = ((closest - c[None]).norm(dim=-1) < bank.radius_m).any(dim=0)
    return ids[near.to(ids.device)]
