"""Crash recovery of the real service process (issue 4 items 1 and 6).

``ngm-service serve --data-dir D`` runs as a subprocess in lockstep mode with 2 training steps
per keyframe (so the map stands still once they are done). Each cycle restarts it on the
same data dir and checks that every keyframe id and graph ``seq`` acknowledged so far is
present (a resend of each acknowledged id is a duplicate; ``status`` counts match), then ingests
more. Even cycles SIGKILL it at a seeded random moment *during* ingest; odd cycles SIGKILL it
while idle right after an ``admin/save`` and recording the SDF at fixed probe points, and the
next start must answer exactly the same SDF once at full speed, as it was recorded (trained
weights restored from the checkpoint; a warming service answers on the torch path, equal to
float rounding only).
The counts are asserted: training ran, graph updates and mid-ingest kills happened, every exact
SDF check ran; a front-end error other than the dying process (BUSY, invalid request) fails.
``NGM_CRASH_CYCLES`` (default 3) cycles, ``NGM_CRASH_SEED`` the seed.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from ngm_client import NgmClient, NgmError, NgmTimeout, NgmUnavailable
from ngm_service.transport.service_process import free_loopback_port
from tests.hardening.serve_config import serve_config

CYCLES = int(os.environ.get("NGM_CRASH_CYCLES", "3"))
SEED = int(os.environ.get("NGM_CRASH_SEED", "7"))
START_TIMEOUT_S = 90.0
CONFIG = serve_config(iterations_per_frame=2)


class Server:
    """One ``ngm-service serve`` subprocess on a fresh loopback port."""

    def __init__(self, config: Path, data_dir: Path, log: Path) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        args = ["--config", str(config), "--data-dir", str(data_dir), "--mode", "lockstep"]
        cmd = [sys.executable, "-m", "ngm_service", "serve", *args, "--listen", self.endpoint]
        self._log = log.open("ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)

    def client(self) -> NgmClient:
        ngm = NgmClient.connect(
            self.endpoint, connect_timeout_s=START_TIMEOUT_S, timeout_s=20.0, ingest_retries=1
        )
        ngm.wait_until_ready(START_TIMEOUT_S)
        return ngm

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)
        self._log.close()


class Ingest:
    """Sends keyframes (and a graph update every 3rd) in order; records what was acknowledged."""

    def __init__(self, ngm: NgmClient, frames: list[Any], acked: dict[str, set[int]]) -> None:
        self.ngm, self.frames, self.acked = ngm, frames, acked
        self.errors: list[str] = []

    def run(self, ids: list[int]) -> None:
        for kid in ids:
            f = self.frames[kid % len(self.frames)]
            try:
                self.acked["maybe"].add(kid)  # logged perhaps, not acknowledged yet
                self.ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
                self.acked["keyframe"].add(kid)
                self.acked["maybe"].discard(kid)
                if kid % 3 == 2:
                    seq = max(self.acked["graph"] | self.acked["sent_graph"], default=0) + 1
                    self.acked["sent_graph"].add(seq)
                    T = f.T_W_C.copy()
                    T[:3, 3] += 0.01
                    self.ngm.update_graph(seq, {kid: T})
                    self.acked["graph"].add(seq)
            except (NgmUnavailable, NgmTimeout):  # the process died: stop, as a front-end would
                return
            except NgmError as exc:  # any other answer is a fault of the service
                self.errors.append(f"{kid}: {type(exc).__name__}: {exc}")
                return


def _verify(ngm: NgmClient, frames: list[Any], acked: dict[str, set[int]]) -> int:
    st = ngm.status()
    assert st.keyframes >= len(acked["keyframe"]), (st.keyframes, len(acked["keyframe"]))
    assert st.keyframes <= len(acked["keyframe"]) + len(acked["maybe"])  # in flight at a kill
    for kid in sorted(acked["maybe"]):  # settle them: present or not, they are stored now
        f = frames[kid % len(frames)]
        ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
        acked["keyframe"].add(kid)
    acked["maybe"].clear()
    if acked["graph"]:
        assert st.last_graph_seq is not None and st.last_graph_seq >= max(acked["graph"])
    lost = 0
    for kid in sorted(acked["keyframe"]):
        f = frames[kid % len(frames)]
        ack = ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)
        lost += not ack.duplicate
    return lost


def _settled_iterations(ngm: NgmClient, quiet_s: float = 0.6, limit_s: float = 60.0) -> int:
    """Training steps once lockstep training has stopped (no new step for ``quiet_s``)."""
    last, since, deadline = -1, time.monotonic(), time.monotonic() + limit_s
    while time.monotonic() < deadline:
        now = ngm.status().iterations
        if now != last:
            last, since = now, time.monotonic()
        elif time.monotonic() - since >= quiet_s:
            return now
        time.sleep(0.1)
    raise AssertionError("lockstep training did not settle")


def _at_full_speed(ngm: NgmClient) -> None:
    """Wait until no kernel compiles in the background: a warming service answers on the torch
    path, which agrees with the numba kernels and the compiled encoding to float rounding only,
    and the SDF before a kill and after the restart must come from the same code."""
    assert not ngm.wait_until_warm(START_TIMEOUT_S).warming, "still warming"


@pytest.mark.timeout(120 + 60 * CYCLES)
def test_sigkill_cycles_lose_nothing(tmp_path: Path, frames: list) -> None:
    rng = random.Random(SEED)
    config = tmp_path / "tiny.yaml"
    config.write_text(yaml.safe_dump(CONFIG))
    data_dir, log = tmp_path / "data", tmp_path / "serve.log"
    probes = np.random.default_rng(SEED).uniform(-1, 1, (256, 3)).astype(np.float32)
    acked: dict[str, set[int]] = {
        "keyframe": set(),
        "graph": set(),
        "maybe": set(),
        "sent_graph": set(),
    }
    expected_sdf: np.ndarray | None = None
    next_id, lost, sdf_checks, mid_ingest, t0 = 0, 0, 0, 0, time.monotonic()
    iterations, ingests = 0, []
    for cycle in range(CYCLES + 1):
        server = Server(config, data_dir, log)
        try:
            ngm = server.client()
            lost += _verify(ngm, frames, acked)
            if expected_sdf is not None:
                _at_full_speed(ngm)
                got = ngm.sdf(probes).sdf_m
                np.testing.assert_array_equal(got, expected_sdf, err_msg=f"cycle {cycle}")
                sdf_checks += 1
                expected_sdf = None
            if cycle == CYCLES:
                ngm.close()
                break
            ingest = Ingest(ngm, frames, acked)
            ingests.append(ingest)
            ingest.run(list(range(next_id, next_id + 3)))
            next_id += 3
            if cycle % 2 == 1:  # idle kill: the map must come back exactly
                trained = _settled_iterations(ngm)
                assert trained > 0, "lockstep training did not run"
                iterations = max(iterations, trained)
                ngm.save()
                _at_full_speed(ngm)
                expected_sdf = np.array(ngm.sdf(probes).sdf_m)
            else:  # kill at a random moment during ingest
                n = 40
                before = len(acked["keyframe"])
                thread = threading.Thread(
                    target=ingest.run, args=(list(range(next_id, next_id + n)),)
                )
                next_id += n
                thread.start()
                time.sleep(rng.uniform(0.02, 0.5))
            server.kill()
            if cycle % 2 == 0:
                thread.join(30)
                assert not thread.is_alive()
                mid_ingest += len(acked["keyframe"]) - before < n
            ngm.close()
        finally:
            if server.proc.poll() is None:
                server.kill()
    elapsed = time.monotonic() - t0
    print(
        f"\ncrash recovery seed={SEED}: {CYCLES} SIGKILL cycles in {elapsed:.1f} s: "
        f"{lost} lost of {len(acked['keyframe'])} acknowledged keyframes and "
        f"{len(acked['graph'])} graph updates; {mid_ingest} kills mid-ingest, {sdf_checks} exact "
        f"SDF checks after idle kills"
    )
    assert lost == 0
    assert [e for i in ingests for e in i.errors] == []
    assert iterations > 0 and len(acked["graph"]) >= CYCLES  # one every 3rd keyframe
    assert sdf_checks == CYCLES // 2 and mid_ingest >= 1
