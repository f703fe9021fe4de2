"""Host <-> device copies of query data that do not stall the device queue (issue 17).

A query uploads its points once and reads its answer back once per chunk; everything in
between stays on the device. On CPU both are free (no copy at all).
"""

from __future__ import annotations

import numpy as np
import torch


def on(t: torch.Tensor, device: torch.device, dtype: torch.dtype | None = None) -> torch.Tensor:
    """``t`` on ``device`` (and as ``dtype``), with no call at all where it is so already:
    the hot paths use it for constants and inputs that normally live there, so that a
    ``.to()`` there always means a real (synchronous) copy (``core.host_sync`` counts it)."""
    if dtype is not None and t.dtype != dtype:
        t = t.to(dtype)
    return t if t.device == device else t.to(device)


def upload(p: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``p`` as float32 on ``device``; from the host to a GPU by one asynchronous copy.

    The host tensor is pinned first so that the copy does not block the host (a pageable
    source makes CUDA copy synchronously).
    """
    p = p if p.dtype == torch.float32 else p.float()
    if p.device == device:
        return p
    if device.type == "cuda" and p.device.type == "cpu":
        return p.pin_memory().to(device, non_blocking=True)
    return p.to(device)


def read_back(t: torch.Tensor) -> np.ndarray:
    """``t`` as a numpy array: the one blocking read of a chunk's answer.

    From a GPU the copy goes to pinned memory asynchronously and the host then waits for the
    stream once; on CPU it is a view.
    """
    if t.device.type == "cuda":
        host = t.to("cpu", non_blocking=True)
        torch.cuda.current_stream(t.device).synchronize()
        t = host
    elif t.device.type != "cpu":  # other accelerators: a plain (synchronous) copy
        t = t.cpu()
    return t.numpy()
