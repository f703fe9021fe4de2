"""Blended SDF throughput without gradient, for ``ngm-bench speed``.

``Mapper.sdf`` at uniform random points in a 6 x 5 x 2.5 m box holding ``fields`` fields at
random centres (about nine in ten points fall inside a field, each blended from up to two), after
``Mapper.warm_up_queries(wait=True)``: the compiled query kernels are ready, as in a service
that has been up for a minute. The fields are untrained: inference costs the same for any
parameter values (each counts one step: the query kernels skip a field that never trained).
"""

from __future__ import annotations

import statistics
import time
from typing import Any

import numpy as np

DEFAULT_SIZES = (1000, 100_000, 1_000_000)
_BOX_M = (6.0, 5.0, 2.5)


def sdf_speed(
    settings: Any, device: Any, fields: int = 60, sizes: tuple[int, ...] = DEFAULT_SIZES
) -> dict[str, Any]:
    """Median wall time and points/s of ``Mapper.sdf`` per query size.

    Args:
        settings: The profile's settings.
        device: Torch device.
        fields: Fields in the map.
        sizes: Points per query (21 timed queries each below 100k points, 7 below 1M, else 3).

    Returns:
        ``{"fields", "warmup_s", "compile_active", "sizes": [{"points", "median_ms",
        "points_per_s", "observed_fraction"}, ...]}``.
    """
    import torch

    from ngm_service.engine.mapper import Mapper

    if fields < 1 or not sizes or min(sizes) < 1:
        raise ValueError(f"fields and sizes must be positive, got {fields}, {sizes}")
    mapper = Mapper.from_settings(settings, device)
    rng = np.random.default_rng(0)
    centres = rng.uniform((0.0, 0.0, 0.0), _BOX_M, (fields, 3)).astype(np.float32)
    ids = mapper.bank.add_fields(torch.from_numpy(centres), torch.zeros(fields, dtype=torch.long))
    if mapper.bank.prior is not None:
        _observe_floor(mapper.bank, ids, float(_BOX_M[2]) / 2)
    # trained once: the query kernels skip the network of a field that never trained (its
    # residual on the prior is zero), which a map in use has few of
    mapper.bank.iterations[ids.to(mapper.bank.iterations.device)] = 1
    warmup_s = mapper.warm_up_queries(wait=True)
    rows = []
    for n in sizes:
        pts = rng.uniform((0.0, 0.0, 0.0), _BOX_M, (n, 3)).astype(np.float32)
        # untimed: first-use allocations, and small queries settle over their first dozen
        # calls (right after the training bench: 4.5 ms, then 2.4 ms for 1,000 points)
        for _ in range(20 if n < 100_000 else 1):
            out = mapper.sdf(pts)
        ms = []
        for _ in range(21 if n < 100_000 else 7 if n < 1_000_000 else 3):
            t0 = time.perf_counter()
            mapper.sdf(pts)
            ms.append(1e3 * (time.perf_counter() - t0))
        median = statistics.median(ms)
        rows.append(
            {
                "points": n,
                "median_ms": median,
                "points_per_s": n / (median / 1e3),
                "observed_fraction": float(np.mean(out.observed)),
            }
        )
    return {
        "fields": fields,
        "warmup_s": warmup_s,
        "compile_active": bool(mapper.bank.encoding.compile_active),
        "sizes": rows,
    }


def _observe_floor(bank: Any, ids: Any, height_m: float) -> None:
    """Fill the priors of fields ``ids`` as if fused from a plane ``z = height_m`` seen from
    above (observed throughout), so that queries take the path of a mapped scene: a field
    whose prior saw nothing answers every point unobserved."""
    import torch

    from ngm_service.map.prior import TSDF_SCALE

    prior, n = bank.prior, bank.prior.n
    k = torch.arange(n**3) % n  # x-major flat index: z is the fastest axis
    z_F = k.double() * prior.spacing_m - prior.radius_m
    for i in ids.tolist():
        z_W = float(bank.T_W_F[i, 2, 3]) + z_F
        s = ((z_W - height_m) / float(bank.truncation_m)).clamp(-1, 1)
        prior.store_dense(torch.tensor([i]), (s * TSDF_SCALE).round().to(torch.int16)[None], 1)
