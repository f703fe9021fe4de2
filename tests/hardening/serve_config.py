"""Settings of the ``ngm-service serve`` subprocesses of the fault tests: the cpu profile
shrunk (one thread, no compile, tiny training steps), status logged rarely."""

from __future__ import annotations

from typing import Any


def serve_config(iterations_per_frame: int = 1) -> dict[str, Any]:
    """The settings dict (``--config`` YAML) of a test's service process."""
    return {
        "device": "cpu",
        "torch_threads": 1,
        "map": {"encoding": {"compile": "off"}},
        "training": {
            "iterations_per_frame": iterations_per_frame,
            "fields_per_step": 2,
            "rays_per_field": 64,
        },
        "engine": {"status_interval_s": 60.0},
    }
