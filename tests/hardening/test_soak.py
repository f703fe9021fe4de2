"""Soak (issue 4 item 4): 8 SDF clients at full rate + 5 keyframes/s, bounded length.

``NGM_SOAK_S`` sets the loaded phase (default 10 s for CI; the issue's 60 s run is by hand with
``python -m ngm_service.transport.soak --seconds 60 --connect EP --json``). Asserts no error other
than BUSY and that training progressed; prints the SDF p50/p99 and iterations/s.
"""

from __future__ import annotations

import json
import os
from typing import Any

import pytest

from ngm_service.transport.soak import run_soak

SOAK_S = float(os.environ.get("NGM_SOAK_S", "10"))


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
