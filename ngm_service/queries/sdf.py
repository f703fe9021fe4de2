"""SDF / colour / observed / gradient queries at arbitrary points (read-only on the map)."""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import torch

from ngm_service.core.types import SdfResult
from ngm_service.map.neighbours import FieldIndex
from ngm_service.queries.blend import blend, evaluate_pairs, find_pairs
from ngm_service.queries.config import QueryConfig

_NO_POSITION_GRAD: weakref.WeakKeyDictionary[Any, bool] = weakref.WeakKeyDictionary()
_GRAD_CHUNK_DIVISOR = 4


def query_sdf(
    bank: Any,
    index: FieldIndex,
    p_W: np.ndarray | torch.Tensor,
    cfg: QueryConfig,
    *,
    with_grad: bool = False,
    with_color: bool = False,
) -> SdfResult:
    """Blended SDF (metres), observed mask, optional colour and gradient at N points.

    Args:
        bank: The field bank.
        index: Index of the fields to blend (usually every alive field).
        p_W: [N, 3] points, world frame, metres.
        cfg: Query settings (k, xi, chunking, gradient step).
        with_grad: Also return d sdf / d p (zero outside every field).
        with_color: Also return the blended colour, clamped to [0, 1], as uint8.

    Returns:
        The answer; ``sdf_m`` is +tau where ``observed`` is false.
    """
    pts = torch.as_tensor(np.asarray(p_W, np.float32) if not torch.is_tensor(p_W) else p_W)
    pts = pts.to(torch.float32).reshape(-1, 3)
    tau = float(bank.truncation_m)
    out = blend(bank, index, pts, cfg, with_color=with_color)
    sdf_m = (out.s * tau).cpu().numpy().astype(np.float32)
    color = None
    if with_color and out.rgb is not None:
        color = to_uint8(out.rgb)
    grad = None
    if with_grad:
        grad = (sdf_gradient(bank, index, pts, cfg) * tau).cpu().numpy().astype(np.float32)
    return SdfResult(sdf_m=sdf_m, observed=out.observed.cpu().numpy(), grad=grad, color=color)


def to_uint8(rgb: torch.Tensor) -> np.ndarray:
    """Raw colour in [0, 1] (clamped) to uint8."""
    return (rgb.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8).cpu().numpy()


def sdf_gradient(bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig) -> torch.Tensor:
    """Gradient of the blended s = SDF / tau at points (zero outside every field).

    ``cfg.gradient_mode`` picks autograd through ``bank.forward`` (weights included),
    central finite differences of step ``cfg.gradient_eps_m``, or ``auto``: autograd unless the
    bank turned out not to be differentiable in positions (then finite differences from then on).

    Args:
        bank: The field bank.
        index: Index of the fields to blend.
        p_W: [n, 3] points, world frame.
        cfg: Query settings.

    Returns:
        [n, 3] ds/dp, per metre, on the bank's device.
    """
    p_W = p_W.to(bank.device, torch.float32).reshape(-1, 3)
    mode = cfg.gradient_mode
    if mode == "auto" and _NO_POSITION_GRAD.get(bank, False):
        mode = "fd"
    if mode == "fd":
        return _gradient_fd(bank, index, p_W, cfg)
    try:
        grad = _gradient_autograd(bank, index, p_W, cfg)
    except (RuntimeError, TypeError):
        if mode == "autograd":
            raise
        grad = None
    if mode == "auto" and (grad is None or (p_W.shape[0] and not bool(grad.abs().sum() > 0))):
        _NO_POSITION_GRAD[bank] = True
        return _gradient_fd(bank, index, p_W, cfg)
    return grad


def _gradient_fd(bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig) -> torch.Tensor:
    eps = cfg.gradient_eps_m
    offsets = torch.cat([torch.eye(3), -torch.eye(3)]).to(p_W) * eps
    grads = []
    step = max(1, cfg.chunk_points // 6)
    for start in range(0, p_W.shape[0], step):
        chunk = p_W[start : start + step]
        probes = (chunk[None, :, :] + offsets[:, None, :]).reshape(-1, 3)
        s = blend(bank, index, probes, cfg).s.reshape(6, -1)
        observed = blend_observed(bank, index, chunk, cfg)
        g = ((s[:3] - s[3:]) / (2.0 * eps)).T
        grads.append(torch.where(observed[:, None], g, torch.zeros_like(g)))
    return torch.cat(grads) if grads else p_W.new_zeros((0, 3))


def blend_observed(
    bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig
) -> torch.Tensor:
    """bool [n]: points inside at least one indexed field."""
    _ids, dist = index.knn(p_W, 1, max_distance_m=float(bank.radius_m))
    return (dist[:, 0] < float(bank.radius_m)).to(p_W.device)


def _gradient_autograd(
    bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig
) -> torch.Tensor | None:
    grads = []
    step = max(1, cfg.chunk_points // _GRAD_CHUNK_DIVISOR)
    centers_W = bank.centers_W().detach()
    for start in range(0, p_W.shape[0], step):
        chunk = p_W[start : start + step].detach()
        pairs = find_pairs(bank, index, chunk, cfg)
        with torch.enable_grad():
            p = chunk.clone().requires_grad_(True)
            pp = p[pairs.point]
            dist = (pp - centers_W[pairs.field]).norm(dim=1)
            logit = -cfg.distance_factor * dist
            logit = logit - logit.detach().max() if logit.numel() else logit
            e = torch.exp(logit)
            if getattr(bank, "prior", None) is None:
                vals = evaluate_pairs(bank.forward, pairs.field, pp, cfg.infer_batch_points)
            else:  # weights times the prior's coverage, as in queries.blend
                vals = evaluate_pairs(
                    _with_coverage(bank), pairs.field, pp, cfg.infer_batch_points, 5
                )
                e = e * vals[:, 4]
            num = p.new_zeros(chunk.shape[0]).index_add(0, pairs.point, e * vals[:, 3])
            den = p.new_zeros(chunk.shape[0]).index_add(0, pairs.point, e)
            s = num / den.clamp_min(1e-30)
            if not s.requires_grad:
                return None
            (g,) = torch.autograd.grad(s.sum(), p, allow_unused=True)
        if g is None:
            return None
        grads.append(torch.where(pairs.observed[:, None], g, torch.zeros_like(g)))
    return torch.cat(grads) if grads else p_W.new_zeros((0, 3))


def _with_coverage(bank: Any):
    """``bank.forward`` with the prior's coverage as a fifth output channel."""

    def forward(field_ids: torch.Tensor, p_W: torch.Tensor) -> torch.Tensor:
        out, cov = bank.forward(field_ids, p_W, with_coverage=True)
        return torch.cat([out, cov[..., None]], dim=-1)

    return forward
