"""Multi-resolution hash encodings batched over fields (shared machinery).

Layout (structure of arrays, points innermost, see notes/cpu_perf.md §5): the tables of a batch of
B fields are ``[B, C, L, T]``; the index maths yields absolute row indices ``[B, L, V, N]`` into
the flattened per-channel table ``[B*L*T]`` plus interpolation weights of the same shape, and one
1-D ``index_select`` / ``index_add_`` per channel does the gather and its backward. The channels
run in parallel Python threads on CPU because those ATen ops are single-threaded and release the
GIL.
"""

from __future__ import annotations

import functools
import threading
from abc import ABC, abstractmethod
from concurrent.futures import ThreadPoolExecutor

import torch
from torch import Tensor

from ngm_service.core.compiled import CompiledOrEager
from ngm_service.map.config import EncodingConfig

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


def gather_sum(table: Tensor, idx: Tensor, w: Tensor, channels: int, stride: int) -> Tensor:
    """``[B, L, C, N]``: ``sum_v w * table[idx + c * stride]`` per channel (fused when compiled)."""
    i = idx.long()
    return torch.stack([(table[i + c * stride] * w).sum(2) for c in range(channels)], dim=2)


def gather_lists(
    table: Tensor, idx: list[Tensor], w: list[Tensor], channels: int, stride: int
) -> Tensor:
    """:func:`gather_sum` from per-vertex ``[B, L, N]`` rows and weights (compiled inference).

    Without the stacked ``[B, L, V, N]`` rows and weights, inductor keeps far fewer
    intermediates in memory: 1.26 -> 1.01 ms for 2,048 pairs, 17.5 -> 16.2 ms for 65,536
    (12 levels, 60 fields, 2-core CPU), bit-identical.
    """
    out = []
    for c in range(channels):
        acc = table[(idx[0] + c * stride).long()] * w[0]
        for i, wv in zip(idx[1:], w[1:], strict=True):
            acc = acc + table[(i + c * stride).long()] * wv
        out.append(acc)
    return torch.stack(out, dim=2)


def gather_threaded(
    table: Tensor, idx: Tensor, w: Tensor, channels: int, stride: int, threaded: bool
) -> Tensor:
    """Eager :func:`gather_sum`: one 1-D ``index_select`` per channel, channels in threads."""
    idx_flat = idx.reshape(-1)

    def gather(c: int) -> Tensor:
        g = table[c * stride :].index_select(0, idx_flat).view(idx.shape)
        return (g * w).sum(dim=2)

    return torch.stack(_per_channel(gather, channels, threaded), dim=2)


class GatherSoA(torch.autograd.Function):
    """``out[c] = sum_v w[v] * table[idx[v] + c * stride]`` with a scatter-add backward.

    ``table`` is the flat ``[B * C * L * T]`` view of a batch of ``[B, C, L, T]`` tables, so
    channel c of every field is reached by the same row indices shifted by ``c * stride``
    (``stride = L * T``): no layout copy, and each channel is a contiguous 1-D view for
    ``index_select`` / ``index_add_``. idx int32/int64 ``[B, L, V, N]``, w ``[B, L, V, N]``,
    output ``[B, L, C, N]``. ``fused`` (optional) computes the forward in one pass (the compiled
    :func:`gather_sum`); the backward is always the eager 1-D ``index_add_``, which beats
    compiled scatters on CPU.
    """

    @staticmethod
    def forward(ctx, table, idx, w, threaded: bool, fused, channels: int, stride: int):
        ctx.save_for_backward(table, idx, w)
        ctx.threaded, ctx.channels, ctx.stride = threaded, channels, stride
        if fused is not None:
            return fused(table, idx, w)
        return gather_threaded(table, idx, w, channels, stride, threaded)

    @staticmethod
    def backward(ctx, grad_out: Tensor):
        table, idx, w = ctx.saved_tensors
        C, stride = ctx.channels, ctx.stride
        idx_flat = idx.reshape(-1)
        grad_table = grad_w = None
        if ctx.needs_input_grad[0]:
            grad_table = torch.zeros_like(table)

            def scatter(c: int) -> None:  # channels write disjoint blocks: thread-safe
                gw = grad_out[:, :, c, None, :] * w
                grad_table[c * stride :].index_add_(0, idx_flat, gw.reshape(-1))

            _per_channel(scatter, C, ctx.threaded)
        if ctx.needs_input_grad[2]:
            grad_w = torch.zeros_like(w)
            for c in range(C):
                g = table[c * stride :].index_select(0, idx_flat).view(idx.shape)
                grad_w = grad_w + grad_out[:, :, c, None, :] * g
        return grad_table, None, grad_w, None, None, None, None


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
        bg = cfg.compile_background
        self._stride = self.levels * self.table_size  # between the channels of one field
        self.field_stride = self.features * self._stride
        """Entries of one field's ``[C, L, T]`` tables in a flat batch of tables."""
        # Index maths and gather compiled as one function (one kernel, no eager round trip of
        # the vertex rows and weights). Training keeps them for the backward scatter;
        # inference gathers from the unstacked per-vertex lists and never returns them. The
        # table's length is symbolic (the whole bank's tables, which grow by half, or a
        # training batch's rows).
        kw = {"background": bg, "dynamic_first_dim": True}
        self._train_fn = CompiledOrEager(
            functools.partial(self._encode, gather_sum, True),
            enabled,
            eager=functools.partial(self._encode, self._gather_eager, True),
            **kw,
        )
        self._infer_fn = CompiledOrEager(
            self._encode_lists,
            enabled,
            eager=functools.partial(self._encode, self._gather_eager, False),
            **kw,
        )

    def _constants(self) -> dict[str, Tensor]:
        """Lattice constants the index maths reads (subclasses add theirs)."""
        return {}

    def place(self, device: torch.device | str) -> None:
        """Move the lattice constants to ``device`` once (the bank's), so that the index maths
        never copies them from the host per call (a synchronous upload each on CUDA)."""
        for name, value in self._constants().items():
            setattr(self, name, value.to(device))

    def _encode(self, gather, keep: bool, table: Tensor, u: Tensor, shift: Tensor, *base: Tensor):
        """Index maths then gather: ``(idx, w, feats)`` with ``keep``, else ``feats``."""
        idx, w = self.index_maths(u, shift, base[0] if base else None)
        feats = gather(table, idx, w, self.features, self._stride)
        return (idx, w, feats) if keep else feats

    def _encode_lists(self, table: Tensor, u: Tensor, shift: Tensor, *base: Tensor) -> Tensor:
        """Inference features through :func:`gather_lists` (the compiled inference path)."""
        idx, w = self.vertex_lists(u, shift, base[0] if base else None)
        return gather_lists(table, idx, w, self.features, self._stride)

    def _gather_eager(self, table: Tensor, idx: Tensor, w: Tensor, channels: int, stride: int):
        threaded = table.device.type == "cpu" and self.cfg.channel_threads
        return gather_threaded(table, idx, w, channels, stride, threaded)

    @abstractmethod
    def shift_init(self, n: int, generator: torch.Generator) -> Tensor:
        """``[n, L, 3]`` per-field random lattice shifts (CPU float32)."""

    @abstractmethod
    def vertex_lists(
        self, u: Tensor, shift: Tensor, base: Tensor | None = None
    ) -> tuple[list[Tensor], list[Tensor]]:
        """:meth:`index_maths` as V per-vertex ``[B, L, N]`` rows and weights (unstacked)."""

    def index_maths(
        self, u: Tensor, shift: Tensor, base: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Vertex rows and weights of unit-cube points (eager, differentiable in ``u``).

        Args:
            u: ``[B, N, 3]`` coordinates, the field cube is ``[0, 1]^3``.
            shift: ``[B, L, 3]`` per-row lattice shifts, or ``[B, L, 3, N]`` per point.
            base: int32 ``[B, 1]`` or ``[B, N]`` offset of each row's (or point's) field in
                the flat tables; None = row b uses field b of a ``[B, C, L, T]`` batch.

        Returns:
            ``(idx int32 [B, L, V, N], w [B, L, V, N])``; ``idx`` addresses channel 0 in the
            flattened tables.
        """
        idx, w = self.vertex_lists(u, shift, base)
        return torch.stack(idx, dim=2), torch.stack(w, dim=2)

    def _level_offsets(self, B: int, device: torch.device, base: Tensor | None) -> Tensor:
        """``[B, L, 1 or N]`` int32 offset of channel 0 of each (field, level) table."""
        if base is None:
            base = torch.arange(B, device=device, dtype=torch.int32)[:, None] * self.field_stride
        lvl = torch.arange(self.levels, device=device, dtype=torch.int32) * self.table_size
        return base[:, None, :] + lvl[None, :, None]

    @staticmethod
    def _shift_per_point(shift: Tensor) -> Tensor:
        """``[B, L, 3, 1 or N]`` view of per-row or per-point shifts."""
        return shift if shift.dim() == 4 else shift[..., None]

    def wait_compiled(self, timeout_s: float | None = None) -> None:
        """Block until background compiles have finished (benchmarks, warm-up)."""
        self._train_fn.wait(timeout_s)
        self._infer_fn.wait(timeout_s)

    def compiling_kernels(self) -> list[str]:
        """Names of the encoding kernels that compile in the background now."""
        kinds = (("training", self._train_fn), ("query", self._infer_fn))
        return [f"{kind} encoding (torch.compile)" for kind, fn in kinds if fn.compiling()]

    @property
    def compile_active(self) -> bool:
        """True while the compiled encoding is in use (false after a fallback)."""
        return self._train_fn.active and self._infer_fn.active

    def prepare_inference(
        self, u: Tensor, table: Tensor, shift: Tensor, base: Tensor | None = None
    ) -> None:
        """Start compiling the inference kernel for the shapes of :meth:`encode`'s arguments,
        without evaluating (a service warms up without a slow eager evaluation)."""
        flat = table.reshape(-1)
        self._infer_fn.prepare(*((flat, u, shift) if base is None else (flat, u, shift, base)))

    def encode(
        self,
        u: Tensor,
        table: Tensor,
        shift: Tensor,
        allow_new: bool = True,
        base: Tensor | None = None,
    ) -> Tensor:
        """Features of points in their fields.

        Args:
            u: ``[B, N, 3]`` unit-cube coordinates.
            table: ``[B, C, L, T]`` tables of the B fields, or with ``base`` any contiguous
                stack of tables (e.g. the whole bank's).
            shift: ``[B, L, 3]`` lattice shifts (or ``[B, L, 3, N]`` per point).
            allow_new: May start a cold compile for a new shape (seconds).
            base: See :meth:`index_maths`.

        Returns:
            ``[B, L * C, N]`` features (level-major).
        """
        B, N, _ = u.shape
        flat = table.reshape(-1)  # a view when the rows were gathered (contiguous)
        threaded = flat.device.type == "cpu" and self.cfg.channel_threads
        args = (flat, u, shift) if base is None else (flat, u, shift, base)
        C, stride = self.features, self._stride
        if u.requires_grad or shift.requires_grad or not self.compile_active:
            # gradients in positions (SDF gradient queries), or eager mode: eager index maths
            # and the threaded 1-D gathers
            idx, w = self.index_maths(u, shift, base)
            out = GatherSoA.apply(flat, idx, w, threaded, None, C, stride)
        elif flat.requires_grad:  # training: the backward scatters with the kept rows
            idx, w, feats = self._train_fn(flat.detach(), *args[1:], allow_new=allow_new)
            out = GatherSoA.apply(flat, idx, w, threaded, _Given(feats), C, stride)
        else:
            out = self._infer_fn(*args, allow_new=allow_new)
        return out.reshape(B, self.out_dim, N)


class _Given:
    """A precomputed forward for :class:`GatherSoA` (the compiled fused encoding's output)."""

    def __init__(self, out: Tensor) -> None:
        self.out = out

    def __call__(self, *_: Tensor) -> Tensor:
        return self.out


def make_encoding(cfg: EncodingConfig) -> Encoding:
    """The encoding named by ``cfg.kind``."""
    if cfg.kind == "permutohedral":
        from ngm_service.map.encoding_permuto import PermutohedralEncoding

        return PermutohedralEncoding(cfg)
    from ngm_service.map.encoding_hash import HashGridEncoding

    return HashGridEncoding(cfg)
