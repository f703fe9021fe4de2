"""Choice of the compute device; never fails at import without CUDA."""

from __future__ import annotations

import logging
from typing import Literal

logger = logging.getLogger(__name__)

DevicePreference = Literal["auto", "cpu", "cuda"]


def cuda_usable() -> bool:
    """True when torch sees a CUDA device that can run a kernel."""
    import torch

    if not torch.cuda.is_available():
        return False
    try:
        torch.zeros(1, device="cuda").add_(1)
    except RuntimeError as exc:  # driver/runtime mismatch shows up only on first use
        logger.warning("CUDA reported available but unusable: %s", exc)
        return False
    return True


def choose_device(preference: DevicePreference = "auto"):
    """Resolve a device preference.

    Args:
        preference: ``auto`` (CUDA when usable, else CPU), ``cpu`` or ``cuda``.

    Returns:
        A ``torch.device``.

    Raises:
        RuntimeError: ``cuda`` was asked for but no usable CUDA device exists.
    """
    import torch

    if preference == "cpu":
        return torch.device("cpu")
    if cuda_usable():
        return torch.device("cuda")
    if preference == "cuda":
        raise RuntimeError("device 'cuda' requested but no usable CUDA device is present")
    return torch.device("cpu")


_FAULT_MARKERS = (
    "CUDA error",
    "device-side assert",
    "illegal memory access",
    "CUBLAS_STATUS",
    "CUDNN_STATUS",
    "cuDNN error",
    "unspecified launch failure",
)


def is_device_fault(exc: BaseException) -> bool:
    """True for an error of the accelerator itself (a device-side assert, an illegal memory
    access, a lost device): CUDA's context is unusable afterwards, so the process must stop
    and be restarted (the write-ahead log loses nothing). Out of memory is not one: the
    allocator recovers, and the memory guard refuses work before it."""
    import torch

    if isinstance(exc, torch.OutOfMemoryError):
        return False
    if isinstance(exc, (torch.AcceleratorError, torch.cuda.CudaError)):
        return True
    return isinstance(exc, RuntimeError) and any(m in str(exc) for m in _FAULT_MARKERS)
