"""Soak (issue 4 item 4): 8 SDF clients at full rate + 5 keyframes/s, bounded length.

``NGM_SOAK_S`` sets the loaded phase (default 10 s for CI; the issue's 60 s run is by hand with
``python -m ngm_service.transport.soak --seconds 60 --connect EP --json``). Asserts no error other
than BUSY, at most 5 % of queries BUSY, a bounded p99, every answer consistent with the known
wall (``wrong_answers``), and that training progressed; prints the report.
"""

from __future__ import annotations

import json
import os
from typing import Any

import pytest

from ngm_service.transport.soak import run_soak

SOAK_S = float(os.environ.get("NGM_SOAK_S", "10"))
P99_LIMIT_MS = 500.0
"""8 clients of 1,000 points on 2 cores while keyframes stream in: measured p99 19 ms."""


@pytest.mark.timeout(SOAK_S + 180)
def test_soak(make_service: Any, zrouter: str) -> None:
    make_service(engine={"mode": "continuous"})
    report = run_soak(zrouter, SOAK_S, clients=8, points=1000, ingest_hz=5.0)
    print("\nsoak:", json.dumps(report))
    assert report["errors"] == {}, report
    assert report["ingest_errors"] == {}, report
    assert report["queries"] > 0
    assert report["ingest_acked"] > 0
    assert report["iterations"][1] > report["iterations"][0], "training did not progress"
    assert report["busy_fraction"] <= 0.05, report
    assert report["wrong_answers"] == 0, report
    assert report["sdf_p99_ms"] < P99_LIMIT_MS, report
