"""The paper's four losses (digest §11.2): colour L1, depth Huber, free-space and TSDF MSE.

Colour and depth apply to rays whose observed surface lies inside the field's segment and whose
rendered termination exceeds the gate; free-space and TSDF residuals are in metres. Every loss
is a mean over the pooled masked elements of the whole batch, computed with multiplicative
masks so that shapes never depend on the data.
"""

from __future__ import annotations

import functools

import torch
from torch import Tensor
from torch.nn.functional import huber_loss

from ngm_service.core.compiled import CompiledOrEager
from ngm_service.rendering.volume import composite, render_weights
from ngm_service.training.config import TrainingConfig
from ngm_service.training.sampling import RayBatch


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


LOSS_ORDER = ("color", "depth", "freespace", "tsdf", "total")
"""Order of :func:`loss_vector`'s entries."""


def tsdf_losses(
    out: Tensor, batch: RayBatch, cfg: TrainingConfig, truncation_m: float, eta: float
) -> dict[str, Tensor]:
    """Weighted losses of one step.

    Args:
        out: ``[B, R, S, 4]`` raw field outputs (r, g, b, s) at ``batch.p_W``.
        batch: The rays and their targets.
        cfg: Loss weights, Huber delta and termination gate.
        truncation_m: tau.
        eta: Geometry factor of the occupancy.

    Returns:
        name -> scalar: ``color``, ``depth``, ``freespace``, ``tsdf`` (weighted) and ``total``.
    """
    vec = loss_vector(out, *batch_tensors(batch), **loss_constants(cfg, truncation_m, eta))
    return dict(zip(LOSS_ORDER, vec.unbind(), strict=True))


def batch_tensors(batch: RayBatch) -> tuple[Tensor, ...]:
    """The tensors of a batch that the losses read, in :func:`loss_vector`'s order."""
    return (
        batch.ray_valid,
        batch.near,
        batch.far,
        batch.l_obs,
        batch.z_per_l,
        batch.rgb,
        batch.l_s,
    )


def loss_constants(cfg: TrainingConfig, truncation_m: float, eta: float) -> dict[str, float]:
    """The scalar settings of :func:`loss_vector` (plain floats: constants when compiled)."""
    return {
        "tau": float(truncation_m),
        "eta": float(eta),
        "gate": float(cfg.termination_gate),
        "huber_delta": float(cfg.huber_delta_m),
        "weights": (
            float(cfg.color_weight),
            float(cfg.depth_weight),
            float(cfg.freespace_weight),
            float(cfg.tsdf_weight),
        ),
    }


def loss_vector(
    out: Tensor,
    ray_valid: Tensor,
    near: Tensor,
    far: Tensor,
    l_obs: Tensor,
    z_per_l: Tensor,
    rgb: Tensor,
    l_s: Tensor,
    *,
    tau: float,
    eta: float,
    gate: float,
    huber_delta: float,
    weights: tuple[float, float, float, float],
) -> Tensor:
    """``[5]`` weighted losses in ``LOSS_ORDER`` (tensors only, so it compiles as one graph)."""
    s = out[..., 3]
    w, term = render_weights(s, eta)
    z = l_s * z_per_l[..., None]
    depth = (w * z).sum(-1)
    color = composite(w, out[..., :3])
    has_depth = ray_valid & (l_obs > 0)
    in_segment = has_depth & (l_obs > near) & (l_obs < far)
    gated = in_segment & (term.detach() > gate)
    z_obs = l_obs * z_per_l
    l_color = _masked_mean((color - rgb).abs().mean(-1), gated)
    huber = huber_loss(depth, z_obs, reduction="none", delta=huber_delta)
    l_depth = _masked_mean(huber, gated)
    sdf_m = s * tau
    ahead = l_obs[..., None] - l_s  # ray distance to the observed surface
    fs_mask = has_depth[..., None] & (ahead > tau)
    l_fs = _masked_mean((sdf_m - tau).square(), fs_mask)
    tsdf_mask = has_depth[..., None] & (ahead.abs() < tau)
    l_tsdf = _masked_mean((sdf_m - ahead).square(), tsdf_mask)
    parts = [wt * x for wt, x in zip(weights, (l_color, l_depth, l_fs, l_tsdf), strict=True)]
    return torch.stack([*parts, parts[0] + parts[1] + parts[2] + parts[3]])


def compiled_loss_vector(
    constants: dict, enabled: bool, background: bool = True
) -> CompiledOrEager:
    """:func:`loss_vector` through ``torch.compile``, forward and backward, for one batch shape.

    Eager, the losses and the volume rendering are ~40 small kernels over ``[B, R, S]`` tensors
    (forward and backward ~14 ms of a ~100 ms step on 2 CPU cores); compiled, a few fused ones
    (~8 ms). Call it as ``fn(out, *batch_tensors(batch))``; other shapes run eager.

    Args:
        constants: :func:`loss_constants`.
        enabled: False always runs eager.
        background: Compile on copies in a daemon thread while steps run eager.
    """
    fn = functools.partial(loss_vector, **constants)
    return CompiledOrEager(fn, enabled, max_shapes=1, background=background, grad=True)
