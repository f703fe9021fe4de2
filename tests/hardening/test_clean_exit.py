"""``serve`` stopped by SIGINT or SIGTERM exits 0 with nothing on stderr after ``bye``: 20
start/stop cycles of the real process (``bench.first_start.stop_cycles``), idle and while
training, two services at a time, each stopped while torch still compiles in the background
(an empty inductor cache per cycle). Before ``cli.entry`` ended the process without the
interpreter's finalisation, some stops aborted there ("terminate called without an active
exception", exit 134; one in eight of the stops of a cold start while training).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from ngm_service.bench.first_start import stop_cycles

pytestmark = pytest.mark.slow

CYCLES = 10
"""Per test: idle, then while training (20 in all)."""


@pytest.mark.parametrize("training", [False, True], ids=["idle", "training"])
def test_service_stops_cleanly(tmp_path: Path, training: bool) -> None:
    results = stop_cycles(CYCLES, tmp_path, training=training, workers=2, idle_max_s=1.0)
    unclean = [r for r in results if not r["clean"]]
    assert not unclean, f"{len(unclean)} of {len(results)} stops unclean: {unclean}"
    assert sum(r["warming"] for r in results) >= CYCLES // 2, "stops meant to meet compiles"
