"""SDF / colour / observed / gradient queries at arbitrary points (read-only on the map)."""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np
import torch

from ngm_service.core.transfer import read_back, upload
from ngm_service.core.types import SdfResult
from ngm_service.map.field_bank import FieldBank
from ngm_service.map.neighbours import FieldIndex
from ngm_service.map.pair_inference import pair_outputs
from ngm_service.queries.blend import blend, evaluate_pairs, find_pairs
from ngm_service.queries.config import QueryConfig

_NO_POSITION_GRAD: weakref.WeakKeyDictionary[Any, bool] = weakref.WeakKeyDictionary()
_GRAD_CHUNK_DIVISOR = 4
_FD_CHUNK_DIVISOR = 6  # six probes a point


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

    The points go to the bank's device once; each chunk's answer (SDF, mask, colour and
    gradient in one tensor) comes back by one read, and nothing else in a chunk waits for the
    device (issue 17).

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
    pts = upload(pts.reshape(-1, 3), torch.device(bank.device))
    # with a gradient, one chunk of the answer is one chunk of either gradient method
    step = max(1, cfg.chunk_points // _FD_CHUNK_DIVISOR) if with_grad else cfg.chunk_points
    mode = _gradient_mode(bank, cfg) if with_grad else None
    host = np.empty((pts.shape[0], 2 + 3 * with_color + 3 * with_grad), np.float32)
    for start in range(0, pts.shape[0], step):
        chunk = pts[start : start + step]
        packed, mode = _chunk_answer(bank, index, chunk, cfg, with_color, mode)
        host[start : start + chunk.shape[0]] = read_back(packed)
    grad = host[:, -3:] if with_grad else None
    if mode == "auto" and len(host) and not np.any(grad):  # not differentiable in positions
        _NO_POSITION_GRAD[bank] = True
        grad = (_gradient_fd(bank, index, pts, cfg) * float(bank.truncation_m)).cpu().numpy()
    color = host[:, 2:5].astype(np.uint8) if with_color else None
    sdf_m, observed = np.ascontiguousarray(host[:, 0]), host[:, 1] > 0.5
    grad = None if grad is None else np.ascontiguousarray(grad, np.float32)
    return SdfResult(sdf_m=sdf_m, observed=observed, grad=grad, color=color)


def _chunk_answer(
    bank: Any,
    index: FieldIndex,
    chunk: torch.Tensor,
    cfg: QueryConfig,
    with_color: bool,
    mode: str | None,
) -> tuple[torch.Tensor, str | None]:
    """``[n, 2 (+3) (+3)]`` SDF (metres), observed, colour (:func:`color_uint8` as floats)
    and gradient (metres per metre) of a chunk, and the gradient mode for the next
    chunk (``auto`` turns into ``fd`` where autograd fails)."""
    tau = float(bank.truncation_m)
    out = blend(bank, index, chunk, cfg, with_color=with_color)
    cols = [out.s[:, None] * tau, out.observed[:, None].to(out.s.dtype)]
    if with_color and out.rgb is not None:
        cols.append(color_uint8(out.rgb).to(out.s.dtype))  # whole numbers: exact in float
    if mode is not None:
        grad, mode = _gradient(bank, index, chunk, cfg, mode)
        cols.append(grad * tau)
    return torch.cat(cols, dim=1), mode


def _gradient_mode(bank: Any, cfg: QueryConfig) -> str:
    if cfg.gradient_mode == "auto" and _NO_POSITION_GRAD.get(bank, False):
        return "fd"
    return cfg.gradient_mode


def _gradient(
    bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig, mode: str
) -> tuple[torch.Tensor, str]:
    """``[n, 3]`` ds/dp by ``mode`` and the mode for what follows: ``fd`` from then on where
    autograd failed in ``auto`` mode (remembered for the bank)."""
    grad = None if mode == "fd" else _try_autograd(bank, index, p_W, cfg, mode)
    if grad is not None:
        return grad, mode
    if cfg.gradient_mode == "auto":
        _NO_POSITION_GRAD[bank] = True
    return _gradient_fd(bank, index, p_W, cfg), "fd"


def _try_autograd(
    bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig, mode: str
) -> torch.Tensor | None:
    """Autograd gradient, or None where the bank is not differentiable and ``mode`` is auto."""
    try:
        grad = _gradient_autograd(bank, index, p_W, cfg)
    except (RuntimeError, TypeError):
        if mode == "autograd":
            raise
        return None
    if grad is None and mode == "autograd":
        raise RuntimeError("the bank is not differentiable in positions")
    return grad


def color_uint8(rgb: torch.Tensor) -> torch.Tensor:
    """Raw colour in [0, 1] (clamped) to uint8, rounded, on its own device."""
    return (rgb.clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8)


def to_uint8(rgb: torch.Tensor) -> np.ndarray:
    """:func:`color_uint8` on the host (one read)."""
    return read_back(color_uint8(rgb))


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

    Raises:
        RuntimeError: ``gradient_mode`` is ``autograd`` and the bank is not differentiable in
            positions (as :func:`query_sdf`).
    """
    p_W = upload(p_W.reshape(-1, 3), torch.device(bank.device))
    grad, mode = _gradient(bank, index, p_W, cfg, _gradient_mode(bank, cfg))
    if mode == "auto" and p_W.shape[0] and not bool(grad.abs().sum() > 0):
        _NO_POSITION_GRAD[bank] = True  # not differentiable in positions after all
        return _gradient_fd(bank, index, p_W, cfg)
    return grad


def _gradient_fd(bank: Any, index: FieldIndex, p_W: torch.Tensor, cfg: QueryConfig) -> torch.Tensor:
    eps = cfg.gradient_eps_m
    eye = torch.eye(3, dtype=p_W.dtype, device=p_W.device)
    offsets = torch.cat([eye, -eye]) * eps
    grads = []
    step = max(1, cfg.chunk_points // _FD_CHUNK_DIVISOR)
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
    """bool [n]: points (on the bank's device) inside at least one indexed field."""
    _ids, dist = index.knn_tensor(p_W, 1, max_distance_m=float(bank.radius_m))
    return dist[:, 0] < float(bank.radius_m)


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
            # padding pairs sit at their field's centre, outside autograd, with no weight
            pp = torch.where(pairs.kept[:, None], p[pairs.point], pairs.p_W)
            logit = -cfg.distance_factor * (pp - centers_W[pairs.field]).norm(dim=1)
            shift = logit.new_zeros(())  # a common factor against underflow
            if logit.numel():
                top = torch.where(pairs.kept, logit.detach(), -torch.inf).amax()
                shift = torch.where(torch.isfinite(top), top, shift)
            e = torch.where(pairs.kept, torch.exp(logit - shift), 0.0)
            vals, cov = _pair_outputs(bank, index, pairs.field, pp, cfg)
            e = e * cov  # weights times the prior's coverage, as in queries.blend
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


def _pair_outputs(
    bank: Any, index: FieldIndex, field: torch.Tensor, pp: torch.Tensor, cfg: QueryConfig
) -> tuple[torch.Tensor, torch.Tensor]:
    """Differentiable raw outputs and prior coverage of pairs: without padding the encoding
    for a ``FieldBank``, else by ``bank.forward`` on equal-length rows."""
    if isinstance(bank, FieldBank):
        return pair_outputs(bank, field, pp)
    bounds = (len(index), int(bank.capacity))
    if getattr(bank, "prior", None) is None:
        vals = evaluate_pairs(bank.forward, field, pp, cfg.infer_batch_points, *bounds)
        return vals, vals.new_ones(vals.shape[0])
    vals = evaluate_pairs(_with_coverage(bank), field, pp, cfg.infer_batch_points, *bounds, 5)
    return vals[:, :4], vals[:, 4]


def _with_coverage(bank: Any):
    """``bank.forward`` with the prior's coverage as a fifth output channel."""

    def forward(field_ids: torch.Tensor, p_W: torch.Tensor) -> torch.Tensor:
        out, cov = bank.forward(field_ids, p_W, with_coverage=True)
        return torch.cat([out, cov[..., None]], dim=-1)

    return forward
