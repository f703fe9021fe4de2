"""The paper's four losses (digest §11.2): colour L1, depth Huber, free-space and TSDF MSE.

Colour and depth apply to rays whose observed surface lies inside the field's segment and whose
rendered termination exceeds the gate; free-space and TSDF residuals are in metres. Every loss
is a mean over the pooled masked elements of the whole batch, computed with multiplicative
masks so that shapes never depend on the data.
"""

from __future__ import annotations

from torch import Tensor
from torch.nn.functional import huber_loss

from ngm_service.rendering.volume import composite, render_weights
from ngm_service.training.config import TrainingConfig
from ngm_service.training.sampling import RayBatch


def _masked_mean(x: Tensor, mask: Tensor) -> Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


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
    tau = truncation_m
    s = out[..., 3]
    w, term = render_weights(s, eta)
    z = batch.l_s * batch.z_per_l[..., None]
    depth = (w * z).sum(-1)
    color = composite(w, out[..., :3])
    has_depth = batch.ray_valid & (batch.l_obs > 0)
    in_segment = has_depth & (batch.l_obs > batch.near) & (batch.l_obs < batch.far)
    gated = in_segment & (term.detach() > cfg.termination_gate)
    z_obs = batch.l_obs * batch.z_per_l
    l_color = _masked_mean((color - batch.rgb).abs().mean(-1), gated)
    huber = huber_loss(depth, z_obs, reduction="none", delta=cfg.huber_delta_m)
    l_depth = _masked_mean(huber, gated)
    sdf_m = s * tau
    ahead = batch.l_obs[..., None] - batch.l_s  # ray distance to the observed surface
    fs_mask = has_depth[..., None] & (ahead > tau)
    l_fs = _masked_mean((sdf_m - tau).square(), fs_mask)
    tsdf_mask = has_depth[..., None] & (ahead.abs() < tau)
    l_tsdf = _masked_mean((sdf_m - ahead).square(), tsdf_mask)
    losses = {
        "color": cfg.color_weight * l_color,
        "depth": cfg.depth_weight * l_depth,
        "freespace": cfg.freespace_weight * l_fs,
        "tsdf": cfg.tsdf_weight * l_tsdf,
    }
    losses["total"] = losses["color"] + losses["depth"] + losses["freespace"] + losses["tsdf"]
    return losses
