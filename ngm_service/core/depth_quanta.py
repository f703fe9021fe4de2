"""Depth pixels as stored: uint16 quanta of a fixed unit, held in int16 tensors.

The keyframe store keeps depth as uint16 multiples of ``depth_unit_m`` (0.25 mm: 16.38 m at
most) in int16-viewed tensors; whoever gathers pixels from those tables (the store, its
RAM-capped variant, the training device's mirror) decodes them here.
"""

from __future__ import annotations

import torch
from torch import Tensor


def metres_from_quanta(q: Tensor, unit_m: float) -> Tensor:
    """float32 metres of int16-viewed uint16 depth quanta ``q`` (0 stays 0: missing).

    The mask undoes the sign of quanta above 32767 (depths beyond 8.19 m at 0.25 mm)."""
    return q.to(torch.int32).bitwise_and(0xFFFF).float() * unit_m
