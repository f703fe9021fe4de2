"""Count the torch calls that would block the host on a CUDA device, on any device.

On CUDA, reading a value back (``.item()``, ``.tolist()``, ``.cpu()``, ``bool(t)``), a shape
that depends on the data (``nonzero``, ``unique``, boolean-mask indexing) or a copy of host
data to the device (``torch.tensor(list, device=...)``, ``.to(device)``) waits for
every kernel queued before it, so a hot path with many of them runs at the speed of the
round trips, not of the card. A ``torch.from_numpy`` view of host memory is not a copy and an
upload with ``non_blocking=True`` (from pinned memory) does not wait, so neither counts.
:class:`HostSyncCounter` is a ``TorchFunctionMode`` that records
each such call with the line that made it, so a CPU test keeps the CUDA path honest without a
card (issue 17; ``tests/training/test_host_syncs.py``). It is strict by design: a ``.to(dev)``
of a tensor already on the device counts too (on CUDA it costs nothing, but on the hot path it
hides whether the source lived on the host).
"""

from __future__ import annotations

import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch.overrides import TorchFunctionMode

_READ_BACK = {
    torch.Tensor.cpu: "cpu()",
    torch.Tensor.numpy: "numpy()",
    torch.Tensor.item: "item()",
    torch.Tensor.tolist: "tolist()",
    torch.Tensor.__bool__: "bool(tensor)",
    torch.Tensor.__int__: "int(tensor)",
    torch.Tensor.__float__: "float(tensor)",
    torch.Tensor.__index__: "tensor as index",
    torch.Tensor.__array__: "numpy array of a tensor",
}
_DATA_SHAPE = {
    torch.nonzero: "nonzero",
    torch.Tensor.nonzero: "nonzero",
    torch.argwhere: "argwhere",
    torch.Tensor.argwhere: "argwhere",
    torch.unique: "unique",
    torch.Tensor.unique: "unique",
    torch.unique_consecutive: "unique_consecutive",
    torch.masked_select: "masked_select",
    torch.Tensor.masked_select: "masked_select",
}
_FROM_HOST = {
    torch.tensor: "torch.tensor(host data, device=)",
    torch.as_tensor: "torch.as_tensor(host data, device=)",
}
_MOVES = {torch.Tensor.to: "to(device)", torch.Tensor.cuda: "cuda()"}
_THIS_FILE = str(Path(__file__))
_TORCH_DIR = str(Path(torch.__file__).parent)


@dataclass(frozen=True)
class HostSync:
    """One call that would block on CUDA.

    Attributes:
        reason: What it is (``"item()"``, ``"nonzero"``, ``"boolean-mask index"``, ...).
        where: ``path:line function`` of the nearest caller outside torch.
    """

    reason: str
    where: str


@dataclass
class HostSyncCounter(TorchFunctionMode):
    """Records :class:`HostSync` events while active (``with HostSyncCounter() as c:``).

    Attributes:
        events: The calls seen, in order.
    """

    events: list[HostSync] = field(default_factory=list)

    def __post_init__(self) -> None:
        super().__init__()

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        reason = sync_reason(func, args, kwargs)
        if reason is not None:
            self.events.append(HostSync(reason, _caller()))
        return func(*args, **kwargs)

    @property
    def count(self) -> int:
        """Number of blocking calls seen."""
        return len(self.events)

    def report(self) -> str:
        """One line per distinct ``(reason, where)`` with its count (for assertion messages)."""
        tally = Counter(self.events)
        return "\n".join(f"{n:4d} x {e.reason:28s} {e.where}" for e, n in tally.items())


def sync_reason(func, args: tuple, kwargs: dict) -> str | None:
    """Why ``func(*args, **kwargs)`` would block on CUDA, or None."""
    if func in _READ_BACK:
        return _READ_BACK[func]
    if func in _DATA_SHAPE:
        return _DATA_SHAPE[func]
    if func is torch.repeat_interleave or func is torch.Tensor.repeat_interleave:
        return None if "output_size" in kwargs else "repeat_interleave without output_size"
    if func is torch.where and len(args) + len(kwargs) == 1:
        return "where(condition)"
    if func in _FROM_HOST:  # host data made on the device: a synchronous copy
        data = args[0] if args else kwargs.get("data")
        on_device = kwargs.get("device") is not None
        return _FROM_HOST[func] if on_device and not isinstance(data, torch.Tensor) else None
    if func in _MOVES:
        if kwargs.get("non_blocking") or (len(args) > 2 and args[2] is True):
            return None  # asynchronous (the code pins the host memory it uploads this way)
        moves = func is torch.Tensor.cuda or _names_device(args[1:], kwargs)
        return _MOVES[func] if moves else None
    if func in (torch.Tensor.__getitem__, torch.Tensor.__setitem__) and len(args) > 1:
        return "boolean-mask index" if _has_bool_index(args[1]) else None
    return None


def _names_device(args: tuple, kwargs: dict) -> bool:
    """``.to(...)`` with a device (a device, a string, or another tensor), not a dtype only."""
    if "device" in kwargs:
        return True
    return any(isinstance(a, (torch.device, str, torch.Tensor)) for a in args)


def _has_bool_index(index) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)


def _caller() -> str:
    frame = sys._getframe(2)
    while frame is not None and (
        frame.f_code.co_filename.startswith(_TORCH_DIR) or frame.f_code.co_filename == _THIS_FILE
    ):
        frame = frame.f_back
    if frame is None:
        return "?"
    code = frame.f_code
    return f"{Path(code.co_filename).name}:{frame.f_lineno} {code.co_name}"
