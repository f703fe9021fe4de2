"""Growing preallocated per-slot tensors."""

from __future__ import annotations

import torch
from torch import Tensor


def grown(t: Tensor, rows: int, fill: float = 0) -> Tensor:
    """``t`` with rows appended up to ``rows`` in all, set to ``fill``.

    One allocation and one pass over it (``torch.cat`` with a ``torch.full`` block writes the new
    rows twice); the copy is what a slot bank's growth costs: ~3 MB a slot with the prior.
    """
    old = t.shape[0]
    if rows <= old:
        return t
    out = torch.empty((rows, *t.shape[1:]), dtype=t.dtype, device=t.device)
    out[:old].copy_(t)
    out[old:].fill_(fill)
    return out
