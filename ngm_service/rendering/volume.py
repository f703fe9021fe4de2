"""Occlusion-aware TSDF volume rendering (paper eq. 3-4).

o_i = 4 sigmoid(eta s_i) sigmoid(-eta s_i) with s = SDF / tau, and w_i = o_i prod_{j<i} (1 - o_j).
Since 1 - o = tanh(eta s / 2)^2 exactly, the transmittance is accumulated in log space from
that form: it stays accurate where o is close to 1 and has no cumprod division in backward.
"""

from __future__ import annotations

import torch
from torch import Tensor

_LOG_EPS = 1e-10


def occupancy(s: Tensor, eta: float) -> Tensor:
    """``o = 4 sigmoid(eta s) sigmoid(-eta s)`` (1 at the surface, 0 far from it)."""
    return 4 * torch.sigmoid(eta * s) * torch.sigmoid(-eta * s)


def render_weights(s: Tensor, eta: float) -> tuple[Tensor, Tensor]:
    """Sample weights along rays.

    Args:
        s: ``[..., S]`` raw SDF outputs (units of tau), samples sorted by distance.
        eta: Geometry factor.

    Returns:
        ``(w [..., S], termination [...])`` with ``termination = sum_i w_i``.
    """
    one_minus_o = torch.tanh(0.5 * eta * s).square()
    log_t = torch.cumsum(torch.log(one_minus_o + _LOG_EPS), dim=-1)
    log_t_excl = torch.cat([torch.zeros_like(log_t[..., :1]), log_t[..., :-1]], dim=-1)
    w = (1 - one_minus_o) * torch.exp(log_t_excl)
    return w, w.sum(-1)


def composite(w: Tensor, values: Tensor) -> Tensor:
    """``sum_i w_i v_i`` for ``values [..., S, D]`` -> ``[..., D]`` (no background)."""
    return (w[..., None] * values).sum(-2)
