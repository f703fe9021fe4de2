"""``ngm-service warm-up``: compile a profile's kernels into the kept cache, and say how long.

It builds the map a ``serve`` of the same settings would build and compiles what that service
compiles in the background at its start (numba's CPU query kernels, torch's training step and
query encoding), into the folders of ``core.compile_cache``. A later ``serve`` with the same
settings and cache then loads them instead of compiling (the Dockerfiles run it at build time).
It also records the time, so that a warming service can estimate how long it has left.

Example:
    $ ngm-service warm-up --profile cpu --device cpu
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from typing import Any

from ngm_service.process_setup import setup_logging

logger = logging.getLogger(__name__)


def warm_up(settings: Any) -> dict[str, Any]:
    """Compile the kernels of ``settings`` (blocking) and record the time.

    Returns:
        JSON-ready report: ``device``, ``profile``, ``numba_s``, ``torch_s``, ``total_s``,
        ``cache`` (library -> folder), ``compile_active`` (no torch fallback to eager),
        ``torch_graphs_cached`` and ``torch_graphs_compiled`` (inductor's FX graph cache).
    """
    import torch

    from ngm_service.app import warm_up_key
    from ngm_service.core.compile_cache import record_warm_up, use_kernel_cache
    from ngm_service.core.device import choose_device
    from ngm_service.engine.mapper import Mapper

    cache = use_kernel_cache(settings.cache_dir)
    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    device = choose_device(settings.device)
    key = warm_up_key(settings, device)  # before compiling: from empty caches or kept ones
    t0 = time.perf_counter()
    mapper = Mapper.from_settings(settings, device)  # loads or compiles the numba kernels
    numba_s = time.perf_counter() - t0
    _say(f"numba kernels: {numba_s:.1f} s")
    t1 = time.perf_counter()
    mapper.warm_up_training()
    mapper.warm_up_queries(wait=True)
    mapper.trainer.wait_compiled()
    torch_s = time.perf_counter() - t1
    hits, misses = _graph_cache_counts()
    _say(f"torch kernels: {torch_s:.1f} s ({hits} graphs from the cache, {misses} compiled)")
    total_s = time.perf_counter() - t0
    record_warm_up(cache.root, key, total_s)
    return {
        "profile": settings.profile,
        "device": str(device),
        "numba_s": round(numba_s, 2),
        "torch_s": round(torch_s, 2),
        "total_s": round(total_s, 2),
        "compile_active": bool(mapper.bank.encoding.compile_active),
        "torch_graphs_cached": hits,
        "torch_graphs_compiled": misses,
        "cache": {name: str(path) for name, path in cache.dirs.items()},
    }


def _graph_cache_counts() -> tuple[int, int]:
    """torch inductor's FX graph cache: graphs loaded from it, graphs compiled (and saved)."""
    from torch._dynamo.utils import counters

    inductor = counters["inductor"]
    return int(inductor["fxgraph_cache_hit"]), int(inductor["fxgraph_cache_miss"])


def _say(msg: str) -> None:
    print(f"ngm-service warm-up: {msg}", file=sys.stderr, flush=True)


def main(args: argparse.Namespace, settings: Any) -> int:
    """Entry point of ``ngm-service warm-up``; prints the report (JSON with ``--json``)."""
    setup_logging("WARNING")
    _say(f"compiling the kernels of profile {settings.profile!r} (device {settings.device})")
    report = warm_up(settings)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        _say(
            f"done in {report['total_s']:.1f} s (numba {report['numba_s']:.1f} s, torch "
            f"{report['torch_s']:.1f} s); kept in {report['cache'].get('numba', '?')} and "
            f"{report['cache'].get('torchinductor', '?')}"
        )
    if settings.map.encoding.compile != "off" and not report["compile_active"]:
        _say("torch.compile fell back to eager (see the log): the service runs slower")
        return 1
    return 0
