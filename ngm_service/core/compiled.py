"""``torch.compile`` of a function with a permanent, logged fallback to eager on any failure.

Used for the encoding's index maths and gather (``map.encoding``) and the training losses
(``training.trainer``): compile errors must never break the service, and a cold compile
(seconds to a minute on a busy CPU) must never stall the caller.
"""

from __future__ import annotations

import logging
import threading
from contextlib import AbstractContextManager, nullcontext

import torch

from ngm_service.core.thread_priority import lower_thread_priority

logger = logging.getLogger(__name__)

COMPILE_NICENESS = 15
"""Niceness of background compile threads (Linux): below queries and training."""


class CompiledOrEager:
    """``torch.compile(fn)`` with a permanent, logged fallback to ``fn`` on any failure.

    Shapes are static, so every new input shape costs a cold compile (seconds to a minute on a
    busy CPU). Only the first ``max_shapes`` distinct shapes are compiled (the training batch, a
    few fixed query chunk sizes); other shapes run eager. With ``background``, a new shape is
    compiled in a daemon thread on copies of its first inputs while calls keep running eager,
    so nothing ever stalls on a compile; the compiled kernel takes over once it is ready.

    Args:
        fn: The eager function (tensor arguments only).
        enabled: False runs eager from the start.
        max_shapes: Distinct input signatures (shape, stride, dtype, device) that may compile.
        background: Compile off the calling thread.
        dynamic_first_dim: The first argument's leading size is symbolic (one kernel for every
            size, e.g. the whole bank's table, which grows by doubling).
        eager: What runs instead of the compiled kernel (default ``fn``; an equivalent that
            is faster without compile).
        grad: Compile (and run) with autograd: the compile also runs a backward through the
            outputs' sum, so the first compiled step does not compile its backward (training
            losses). Without it everything runs under ``torch.no_grad``.
    """

    def __init__(
        self,
        fn,
        enabled: bool,
        max_shapes: int = 4,
        background: bool = True,
        dynamic_first_dim: bool = False,
        eager=None,
        grad: bool = False,
    ):
        self.fn = fn
        self.grad = grad
        self.eager = eager or fn
        self.active = enabled
        self.dynamic_first_dim = dynamic_first_dim
        self.max_shapes = max_shapes
        self.background = background
        self._ready: dict[tuple, bool] = {}  # signature -> compiled and usable
        self._compiled = None
        self._lock = threading.Lock()
        self._threads: list[threading.Thread] = []

    @property
    def name(self) -> str:
        return getattr(self.fn, "__name__", None) or getattr(self.fn, "func", self.fn).__name__

    def _fail(self, exc: Exception) -> None:
        logger.warning("torch.compile of %s failed, using eager: %s", self.name, exc)
        self.active = False

    def _compile(self, key: tuple, args: tuple) -> None:
        if self.background:  # a compile takes seconds of CPU: after queries and training
            lower_thread_priority(COMPILE_NICENESS)
        try:
            with self._lock:
                if self._compiled is None:
                    self._compiled = torch.compile(self.fn, dynamic=False)
            with self._autograd():
                out = self._compiled(*self._mark(args))
                if self.grad:
                    out.sum().backward()
            self._ready[key] = True
        except Exception as exc:  # compile problems must never break the service
            self._fail(exc)

    def _autograd(self) -> AbstractContextManager:
        return nullcontext() if self.grad else torch.no_grad()

    def _mark(self, args: tuple) -> tuple:
        if self.dynamic_first_dim:
            torch._dynamo.mark_dynamic(args[0], 0)
        return args

    def compiling(self) -> bool:
        """True while a background compile started so far is still running."""
        return any(t.is_alive() for t in self._threads)

    def wait(self, timeout_s: float | None = None) -> None:
        """Block until the background compiles started so far have finished."""
        for t in list(self._threads):
            t.join(timeout_s)

    def _key(self, args: tuple) -> tuple:
        key = tuple((tuple(a.shape), a.stride(), a.dtype, a.device) for a in args)
        if self.dynamic_first_dim:
            key = ((None, *key[0][0][1:]), *key[0][1:]), *key[1:]
        return key

    def prepare(self, *args) -> bool:
        """Start compiling for the signature of ``args`` without running anything else.

        Returns:
            Whether the signature is compiled or compiling (false: eager only).
        """
        if not self.active:
            return False
        key = self._key(args)
        if key in self._ready:
            return True
        if len(self._ready) >= self.max_shapes:
            return False
        self._ready[key] = False
        if self.background or self.grad:  # a compile's backward must not reach the caller's
            args = tuple(a.detach().clone().requires_grad_(a.requires_grad) for a in args)
        if self.background:
            name = f"ngm-compile-{self.name}"
            t = threading.Thread(target=self._compile, args=(key, args), daemon=True, name=name)
            self._threads.append(t)
            t.start()
        else:
            self._compile(key, args)
        return True

    def __call__(self, *args, allow_new: bool = True):
        """Run compiled where ready; ``allow_new=False`` never starts a new compile."""
        if not self.active:
            return self.eager(*args)
        key = self._key(args)
        if key not in self._ready and not (allow_new and self.prepare(*args)):
            return self.eager(*args)
        if not self._ready[key] or not self.active:
            return self.eager(*args)
        try:
            with self._autograd():
                return self._compiled(*self._mark(args))
        except Exception as exc:  # e.g. a recompile that fails later
            self._fail(exc)
            return self.eager(*args)
