"""Multi-resolution hash encodings batched over fields (shared machinery).

Layout (structure of arrays, points innermost, see notes/cpu_perf.md §5): the tables of a batch of
B fields are ``[B, C, L, T]``; the index maths yields absolute row indices ``[B, L, V, N]`` into
the flattened per-channel table ``[B*L*T]`` plus interpolation weights of the same shape, and one
1-D ``index_select`` / ``index_add_`` per channel does the gather and its backward. The channels
run in parallel Python threads on CPU because those ATen ops are single-threaded and release the
GIL.
"""

from __future__ import annotations

import logging
import threading
from abc import ABC, abstractmethod
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from ngm_service.map.config import EncodingConfig

logger = logging.getLogger(__name__)

_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=4, thread_name_prefix="ngm-gather")
        return _POOL


def _per_channel(fn, channels: int, threaded: bool) -> list:
    """Run ``fn(c)`` for every channel, channel 0 on the calling thread."""
    if not threaded or channels == 1:
        return [fn(c) for c in range(channels)]
    futures = [_pool().submit(fn, c) for c in range(1, channels)]
    first = fn(0)
    return [first, *[f.result() for f in futures]]


def gather_sum(table: Tensor, idx: Tensor, w: Tensor) -> Tensor:
    """``[B, L, C, N]``: ``sum_v w * table[c][idx]`` for every channel (fused when compiled)."""
    i = idx.long()
    return torch.stack([(table[c][i] * w).sum(2) for c in range(table.shape[0])], dim=2)


class CompiledOrEager:
    """``torch.compile(fn)`` with a permanent, logged fallback to ``fn`` on any failure.

    Shapes are static, so every new input shape costs a cold compile (seconds); only the first
    ``max_shapes`` distinct shapes are compiled (the training batch, a few fixed query chunk
    sizes) and any other shape runs eager, so odd-sized requests never stall on a compile.

    Args:
        fn: The eager function.
        enabled: False runs eager from the start.
        max_shapes: Distinct input-shape signatures that may be compiled.
    """

    def __init__(self, fn, enabled: bool, max_shapes: int = 4) -> None:
        self.fn = fn
        self.active = enabled
        self.max_shapes = max_shapes
        self._shapes: set[tuple] = set()
        self._compiled = None

    def __call__(self, *args):
        if not self.active:
            return self.fn(*args)
        key = tuple((tuple(a.shape), a.dtype, a.device) for a in args)
        if key not in self._shapes:
            if len(self._shapes) >= self.max_shapes:
                return self.fn(*args)
            self._shapes.add(key)
        try:
            if self._compiled is None:
                self._compiled = torch.compile(self.fn, dynamic=False)
            with torch.no_grad():
                return self._compiled(*args)
        except Exception as exc:  # compile problems must never break the service
            logger.warning("torch.compile of %s failed, using eager: %s", self.fn.__name__, exc)
            self.active = False
            self._compiled = None
            return self.fn(*args)


class GatherSoA(torch.autograd.Function):
    """``out[c] = sum_v w[v] * table[c][idx[v]]`` with a scatter-add backward per channel.

    Shapes: table ``[C, M]``, idx int32/int64 ``[B, L, V, N]`` (values in ``[0, M)``),
    w ``[B, L, V, N]``; output ``[B, L, C, N]``. ``fused`` (optional) computes the forward in
    one pass (the compiled :func:`gather_sum`); the backward is always the eager 1-D
    ``index_add_``, which beats compiled scatters on CPU.
    """

    @staticmethod
    def forward(ctx, table: Tensor, idx: Tensor, w: Tensor, threaded: bool, fused=None):
        ctx.save_for_backward(table, idx, w)
        ctx.threaded = threaded
        if fused is not None:
            return fused(table, idx, w)
        idx_flat = idx.reshape(-1)

        def gather(c: int) -> Tensor:
            g = table[c].index_select(0, idx_flat).view(idx.shape)
            return (g * w).sum(dim=2)

        return torch.stack(_per_channel(gather, table.shape[0], threaded), dim=2)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        table, idx, w = ctx.saved_tensors
        idx_flat = idx.reshape(-1)
        grad_table = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_table = torch.zeros_like(table)

            def scatter(c: int) -> None:
                gw = grad_out[:, :, c, None, :] * w
                grad_table[c].index_add_(0, idx_flat, gw.reshape(-1))

            _per_channel(scatter, table.shape[0], ctx.threaded)
        if ctx.needs_input_grad[2]:
            grad_w = torch.zeros_like(w)
            for c in range(table.shape[0]):
                g = table[c].index_select(0, idx_flat).view(idx.shape)
                grad_w = grad_w + grad_out[:, :, c, None, :] * g
        return grad_table, None, grad_w, None, None


class Encoding(ABC):
    """A hash encoding of unit-cube coordinates, batched over fields.

    Attributes:
        levels: L.
        features: C, features per level.
        table_size: T, entries per level.
        vertices: V, interpolation vertices per level (4 permutohedral, 8 voxel).
        out_dim: ``L * C``, level-major ``[l0 f0, l0 f1, l1 f0, ...]``.
    """

    vertices: int = 0

    def __init__(self, cfg: EncodingConfig) -> None:
        self.cfg = cfg
        self.levels = cfg.levels
        self.features = cfg.features_per_level
        self.table_size = 2**cfg.log2_table_size
        self.out_dim = self.levels * self.features
        enabled = cfg.compile != "off"
        self._index_fn = CompiledOrEager(self.index_maths, enabled)
        self._gather_fn = CompiledOrEager(gather_sum, enabled)

    @abstractmethod
    def shift_init(self, n: int, generator: torch.Generator) -> Tensor:
        """``[n, L, 3]`` per-field random lattice shifts (CPU float32)."""

    @abstractmethod
    def index_maths(self, u: Tensor, shift: Tensor) -> tuple[Tensor, Tensor]:
        """Vertex rows and weights of unit-cube points (eager, differentiable in ``u``).

        Args:
            u: ``[B, N, 3]`` coordinates, the field cube is ``[0, 1]^3``.
            shift: ``[B, L, 3]`` per-field lattice shifts.

        Returns:
            ``(idx int32 [B, L, V, N], w [B, L, V, N])``; ``idx`` addresses the flattened
            ``[B * L * T]`` table of the batch.
        """

    def _level_offsets(self, B: int, device: torch.device) -> Tensor:
        """``[B, L, 1, 1]`` int32 row offset of each (field, level) table."""
        off = torch.arange(B * self.levels, device=device, dtype=torch.int32) * self.table_size
        return off.view(B, self.levels, 1, 1)

    @property
    def compile_active(self) -> bool:
        """True while the compiled index maths is in use (false after a fallback)."""
        return self._index_fn.active

    def indices(self, u: Tensor, shift: Tensor) -> tuple[Tensor, Tensor]:
        """:meth:`index_maths`, through ``torch.compile`` when enabled and nothing needs grad."""
        if u.requires_grad or shift.requires_grad:
            return self.index_maths(u, shift)
        return self._index_fn(u, shift)

    def encode(self, u: Tensor, table: Tensor, shift: Tensor) -> Tensor:
        """Features of points in their fields.

        Args:
            u: ``[B, N, 3]`` unit-cube coordinates.
            table: ``[B, C, L, T]`` tables of the B fields.
            shift: ``[B, L, 3]`` lattice shifts.

        Returns:
            ``[B, L * C, N]`` features (level-major).
        """
        B, N, _ = u.shape
        idx, w = self.indices(u, shift)
        flat = table.transpose(0, 1).reshape(self.features, -1)  # [C, B*L*T]
        threaded = flat.device.type == "cpu" and self.cfg.channel_threads
        fused = self._gather_fn if self._gather_fn.active and not w.requires_grad else None
        out = GatherSoA.apply(flat, idx, w, threaded, fused)  # [B, L, C, N]
        return out.reshape(B, self.out_dim, N)


def make_encoding(cfg: EncodingConfig) -> Encoding:
    """The encoding named by ``cfg.kind``."""
    if cfg.kind == "permutohedral":
        from ngm_service.map.encoding_permuto import PermutohedralEncoding

        return PermutohedralEncoding(cfg)
    from ngm_service.map.encoding_hash import HashGridEncoding

    return HashGridEncoding(cfg)
