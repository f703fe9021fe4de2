"""The losses through ``torch.compile`` (forward and backward), compiled in the background.

Eager, the losses and the volume rendering are ~40 small kernels over ``[B, R, S]`` tensors
(forward and backward ~14 ms of a ~100 ms step on 2 CPU cores); compiled, a few fused ones
(~8 ms). The first batch shape is compiled on copies in a daemon thread while steps run eager,
so a step never waits for a cold compile; any compile error disables the compiled path for good
(logged once).
"""

from __future__ import annotations

import logging
import threading
from typing import Any

import torch
from torch import Tensor

from ngm_service.training.losses import loss_vector

logger = logging.getLogger(__name__)


class CompiledLossVector:
    """``loss_vector`` compiled for one batch shape, eager for every other.

    Args:
        constants: Keyword scalars of ``loss_vector`` (``losses.loss_constants``).
        enabled: False always runs eager.
        background: Compile in a daemon thread (else on the first call).
    """

    def __init__(self, constants: dict[str, Any], enabled: bool, background: bool = True):
        self._kw = constants
        self.active = enabled
        self._background = background
        self._key: tuple | None = None
        self._ready = False
        self._compiled: Any = None  # torch.compile imports inductor: only when first needed
        self._thread: threading.Thread | None = None

    def __call__(self, out: Tensor, tensors: tuple[Tensor, ...]) -> Tensor:
        """``[5]`` losses of raw outputs ``out`` and the batch's ``tensors``."""
        if not self.active:
            return loss_vector(out, *tensors, **self._kw)
        key = tuple((tuple(t.shape), t.dtype, t.device) for t in (out, *tensors))
        if self._key is None:
            self._key = key
            self._start_compile(out, tensors)
        if self._ready and key == self._key:
            try:
                return self._compiled(out, *tensors, **self._kw)
            except Exception as exc:  # a failing recompile must never break training
                self._fail(exc)
        return loss_vector(out, *tensors, **self._kw)

    def wait(self, timeout_s: float | None = None) -> None:
        """Block until a background compile has finished."""
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _start_compile(self, out: Tensor, tensors: tuple[Tensor, ...]) -> None:
        copies = (out.detach().clone().requires_grad_(), *(t.detach().clone() for t in tensors))
        if not self._background:
            self._compile(copies)
            return
        self._thread = threading.Thread(
            target=self._compile, args=(copies,), daemon=True, name="ngm-compile-losses"
        )
        self._thread.start()

    def _compile(self, copies: tuple[Tensor, ...]) -> None:
        try:
            self._compiled = torch.compile(loss_vector, dynamic=False)
            vec = self._compiled(*copies, **self._kw)
            vec[-1].backward()  # compiles the backward graph too
            self._ready = True
        except Exception as exc:  # compile problems must never break the service
            self._fail(exc)

    def _fail(self, exc: Exception) -> None:
        logger.warning("torch.compile of the losses failed, using eager: %s", exc)
        self.active = False
