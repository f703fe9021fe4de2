"""Neural Graph Map mapping service."""

__version__ = "0.1.0"
