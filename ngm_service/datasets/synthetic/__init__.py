"""Procedural RGB-D scenes with exact ground truth: rooms and multi-room apartments."""

from ngm_service.datasets.synthetic.dataset import SyntheticDataset
from ngm_service.datasets.synthetic.scenes import KINDS, SyntheticScene, make_scene

__all__ = ["KINDS", "SyntheticDataset", "SyntheticScene", "make_scene"]
