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
