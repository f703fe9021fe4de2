"""One image size per map, enforced before a keyframe is logged or acknowledged.

The keyframe store holds images of one size (the first keyframe's). Checked only when the
mapper applied the keyframe, a keyframe of another size was acknowledged (``ack="accepted"``)
and then dropped; an ack must mean stored, so the engine refuses it at submit instead, with the
sizes named, and nothing is logged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ngm_service.core.errors import InvalidInput


class ImageSizeRule:
    """The image size this map's keyframes have (None until the first one is accepted)."""

    def __init__(self) -> None:
        self.hw: tuple[int, int] | None = None

    def seed(self, mapper: Any) -> None:
        """Take the size of the keyframes a mapper already stores (after recovery)."""
        store = getattr(mapper, "store", None)
        hw = tuple(int(n) for n in getattr(store, "image_hw", (0, 0)))
        self.hw = (hw[0], hw[1]) if len(hw) == 2 and hw[0] > 0 else None

    def reset(self) -> None:
        """Forget the size (the map was reset)."""
        self.hw = None

    def check(self, depth_m: Any) -> None:
        """Accept a keyframe of this size, or raise.

        Raises:
            InvalidInput: The size differs from the map's keyframes (nothing changes).
        """
        shape = np.shape(depth_m)
        hw = (int(shape[0]), int(shape[1])) if len(shape) >= 2 else (0, 0)
        if self.hw is None:
            self.hw = hw
        elif hw != self.hw:
            raise InvalidInput(
                f"depth_m: image size {hw[0]}x{hw[1]} (HxW) differs from this map's keyframes "
                f"({self.hw[0]}x{self.hw[1]}): a map stores one resolution; send images of that "
                "size (resize on the front-end) or reset the map"
            )
