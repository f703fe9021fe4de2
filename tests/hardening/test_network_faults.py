"""Network faults during ingest: a service restart, a router restart, a 10 s partition.

Real parts only: ``ngm-service serve --data-dir D`` subprocesses (continuous mode, the tiny cpu
settings), a separate router process where one is needed (a Python Zenoh router session: the
wheel has no ``zenohd``), real client sessions on loopback, and for the partition a TCP proxy
in this file between the front-end and the service's router. A front-end thread streams
keyframes 64x48 (a graph update after every 5th) through ``NgmClient``; mid-stream the fault
hits. Afterwards:

- every call either returned an ``Ack`` or raised (the front-end was told), none hung;
- every acknowledged keyframe and graph update is in the service's write-ahead log exactly
  once, and so is every keyframe in the end (those that raised are resent; a resend of one
  that had reached the log is answered ``duplicate``, of one that had not is stored);
- resending every keyframe afterwards gets only duplicates (the live service agrees);
- the client's ``watch_service`` saw the service go and come back.

The partition starts by losing replies for 0.5 s (the request in flight is logged, its ack
lost), so a resend answered ``duplicate`` (30 s budget) or a raised call that was logged (3 s
budget) is asserted, not left to chance. Each test prints what it measured (how long the
fault lasted, the call in flight, the first ack after it, when liveliness saw it, the longest
front-end step, acks, duplicates, failures). The bar: ``pytest -k "partition or router_restart
or service_restart"``.
"""

from __future__ import annotations

import collections
import contextlib
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from ngm_client import NgmClient, NgmError, NgmUnavailable
from ngm_schemas import Ack
from ngm_service.storage.recovery import wal_dir
from ngm_service.storage.wal import WriteAheadLog
from ngm_service.transport.service_process import free_loopback_port
from tests.hardening.serve_config import serve_config

N_KEYFRAMES = 40
GRAPH_EVERY = 5
FAULT_AFTER = 12  # acknowledged keyframes before the fault hits (not next to a graph update)
PARTITION_S = 10.0
REPLIES_LOST_S = 0.5  # the partition's first part: requests get through, replies do not
START_TIMEOUT_S = 60.0
CONFIG = serve_config()
ROUTER = """
import json, sys, time, zenoh
cfg = zenoh.Config()
for k, v in {"mode": "router", "scouting/multicast/enabled": False,
             "scouting/gossip/enabled": False, "scouting/delay": 0,
             "listen/endpoints": [sys.argv[1]], "connect/endpoints": []}.items():
    cfg.insert_json5(k, json.dumps(v))
session = zenoh.open(cfg)
print("ready", flush=True)
while True:
    time.sleep(3600)
"""


def _endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


class Proc:
    """A child process logging to a file; SIGKILLed (or left) at ``stop``."""

    def __init__(self, cmd: list[str], log: Path) -> None:
        self._log = log.open("ab")
        self.proc = subprocess.Popen(cmd, stdout=self._log, stderr=subprocess.STDOUT)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(30)
        self._log.close()


def serve(config: Path, data_dir: Path, log: Path, *, listen: str = "", connect: str = "") -> Proc:
    """``ngm-service serve`` with its own router on ``listen``, or a client of ``connect``."""
    args = ["--config", str(config), "--data-dir", str(data_dir)]
    args += ["--listen", listen] if listen else ["--connect", connect]
    return Proc([sys.executable, "-m", "ngm_service", "serve", *args], log)


def router(endpoint: str, log: Path) -> Proc:
    """A separate Zenoh router process on ``endpoint``; returns once it listens."""
    offset = log.stat().st_size if log.exists() else 0  # a restart appends to the same log
    proc = Proc([sys.executable, "-c", ROUTER, endpoint], log)
    deadline = time.monotonic() + 30
    while b"ready" not in log.read_bytes()[offset:]:
        assert proc.proc.poll() is None, log.read_text()
        assert time.monotonic() < deadline, "the router did not start"
        time.sleep(0.02)
    return proc


class Proxy:
    """TCP forwarder 127.0.0.1:<port> -> 127.0.0.1:<target>; ``cut`` drops the link.

    While cut, every forwarded connection is closed and new ones are accepted and closed at
    once (the peer sees its link break and its reconnects fail); ``heal`` forwards again.
    ``cut(replies_lost_s=t)`` first stops forwarding towards the client for ``t`` seconds
    (requests still reach the service, their replies are lost), then cuts.
    """

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.listener.settimeout(0.1)
        self.port = int(self.listener.getsockname()[1])
        self.refused = 0
        self.cut_links = 0
        self._lock = threading.Lock()
        self._open: list[socket.socket] = []
        self._cut = threading.Event()
        self._mute = threading.Event()  # drop what flows towards the client
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True)]
        self._threads[0].start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self.listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self._cut.is_set():
                conn.close()
                self.refused += 1
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=5)
            except OSError:
                conn.close()
                continue
            conn.settimeout(None)
            upstream.settimeout(None)
            with self._lock:
                self._open += [conn, upstream]
            for src, dst, back in ((conn, upstream, False), (upstream, conn, True)):
                t = threading.Thread(target=self._pump, args=(src, dst, back), daemon=True)
                t.start()
                self._threads.append(t)

    def _pump(self, src: socket.socket, dst: socket.socket, back: bool) -> None:
        try:
            while data := src.recv(1 << 16):
                if not (back and self._mute.is_set()):
                    dst.sendall(data)
        except OSError:
            pass
        finally:
            _close(src, dst)

    def cut(self, replies_lost_s: float = 0.0) -> None:
        if replies_lost_s > 0:
            self._mute.set()
            time.sleep(replies_lost_s)
        self._cut.set()
        with self._lock:
            links, self._open = self._open, []
        self.cut_links += len(links) // 2
        _close(*links)
        self._mute.clear()

    def heal(self) -> None:
        self._cut.clear()

    def close(self) -> None:
        self._stop.set()
        self.cut()
        self.listener.close()
        for t in self._threads:
            t.join(5)


def _close(*socks: socket.socket) -> None:
    for s in socks:
        with contextlib.suppress(OSError):
            s.shutdown(socket.SHUT_RDWR)
        s.close()


@dataclass
class FrontEnd:
    """Streams keyframes ``0..n-1``, with a graph update after every 5th acknowledged one.

    Like a real back-end, the poses of a graph update that raised are carried into the next
    one (a later ``seq`` makes an earlier one stale: the service answers a resend of it as a
    duplicate without applying it), and the last one is resent with its own ``seq``.
    """

    ngm: NgmClient
    frames: list[Any]
    n: int = N_KEYFRAMES
    acked: dict[int, Ack] = field(default_factory=dict)
    failed: dict[int, NgmError] = field(default_factory=dict)
    graph_acked: dict[int, Ack] = field(default_factory=dict)
    graph_failed: dict[int, NgmError] = field(default_factory=dict)
    graph_poses: dict[int, np.ndarray] = field(default_factory=dict)  # not acknowledged yet
    graph_named: set[int] = field(default_factory=set)  # every keyframe a graph update moved
    seq: int = 0
    ack_times: list[float] = field(default_factory=list)
    longest_step_s: float = 0.0
    current: str = ""

    def keyframe(self, kid: int) -> Ack:
        f = self.frames[kid % len(self.frames)]
        return self.ngm.add_keyframe(kid, f.rgb, f.depth_m, f.intrinsics, f.T_W_C)

    def graph(self, seq: int) -> None:
        self.current = f"graph seq {seq}"
        try:
            self.graph_acked[seq] = self.ngm.update_graph(seq, self.graph_poses)
            self.graph_poses = {}
        except NgmError as exc:
            self.graph_failed[seq] = exc

    def run(self) -> None:
        for kid in range(self.n):
            t0 = time.monotonic()
            self.current = f"keyframe {kid}"
            try:
                self.acked[kid] = self.keyframe(kid)
                self.ack_times.append(time.monotonic())
            except NgmError as exc:
                self.failed[kid] = exc
            if kid in self.acked and kid % GRAPH_EVERY == GRAPH_EVERY - 1:
                T = self.frames[kid % len(self.frames)].T_W_C.copy()
                T[:3, 3] += 0.01
                self.graph_poses[kid] = T
                self.graph_named.add(kid)
                self.seq += 1
                self.graph(self.seq)
            self.longest_step_s = max(self.longest_step_s, time.monotonic() - t0)
        self.current = "done"

    def start(self) -> threading.Thread:
        thread = threading.Thread(target=self.run, daemon=True)
        thread.start()
        return thread

    def wait_acked(self, count: int, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while len(self.acked) < count:
            assert time.monotonic() < deadline, f"only {len(self.acked)} acks"
            assert not self.failed, self.failed
            time.sleep(0.005)

    def first_ack_after(self, t: float) -> float:
        """Seconds from ``t`` to the first acknowledgement after it."""
        return min(a for a in self.ack_times if a > t) - t


class Watch:
    """``watch_service`` events as (monotonic time, up)."""

    def __init__(self, ngm: NgmClient) -> None:
        self.events: list[tuple[float, bool]] = []
        self.handle = ngm.watch_service(lambda up: self.events.append((time.monotonic(), up)))

    def states(self) -> list[bool]:
        return [up for _, up in self.events]

    def first(self, up: bool, after: float) -> float:
        """Seconds from ``after`` to the first event ``up`` after it."""
        return min(t for t, u in self.events if u == up and t >= after) - after


@dataclass
class Logged:
    """What the write-ahead log holds: records per keyframe id and per graph seq."""

    keyframes: collections.Counter[int]
    graphs: collections.Counter[int]
    moved: set[int]  # keyframes some logged graph update gave a pose


def logged(data_dir: Path) -> Logged:
    out = Logged(collections.Counter(), collections.Counter(), set())
    log = WriteAheadLog(wal_dir(data_dir))
    try:
        for record in log.replay():
            if record.kind == "keyframe":
                out.keyframes[record.value.keyframe_id] += 1
            else:
                out.graphs[record.value.seq] += 1
                out.moved |= set(record.value.poses_W_C)
    finally:
        log.close()
    return out


def _connect(endpoint: str, **kwargs: Any) -> NgmClient:
    ngm = NgmClient.connect(endpoint, connect_timeout_s=START_TIMEOUT_S, **kwargs)
    ngm.wait_until_ready(START_TIMEOUT_S)
    return ngm


def _settle(ngm: NgmClient, fe: FrontEnd, data_dir: Path) -> dict[str, int]:
    """Resend what raised, check the log and the service; the counts for the report."""
    resent_dup = 0
    before = logged(data_dir)
    assert set(fe.acked) <= set(before.keyframes), set(fe.acked) - set(before.keyframes)
    assert set(fe.graph_acked) <= set(before.graphs), set(fe.graph_acked) - set(before.graphs)
    for kid in sorted(fe.failed):
        ack = fe.keyframe(kid)
        assert ack.duplicate == (kid in before.keyframes), (kid, ack)
        resent_dup += ack.duplicate
    if fe.graph_poses:  # the last graph update raised: resend it, same seq
        fe.graph(fe.seq)
        assert not fe.graph_poses, fe.graph_failed
    after = logged(data_dir)
    keyframes = after.keyframes
    assert set(keyframes) == set(range(fe.n)), f"missing {set(range(fe.n)) - set(keyframes)}"
    twice = {k: c for k, c in keyframes.items() if c != 1}
    assert not twice, f"keyframes logged more than once: {twice}"
    assert all(c == 1 for c in after.graphs.values()), after.graphs
    assert set(fe.graph_acked) <= set(after.graphs)
    assert fe.graph_named <= after.moved, fe.graph_named - after.moved
    deadline = time.monotonic() + 30
    while ngm.status().keyframes < fe.n:  # continuous mode applies a moment after the ack
        assert time.monotonic() < deadline, ngm.status()
        time.sleep(0.1)
    assert ngm.status().keyframes == fe.n
    again = [fe.keyframe(kid) for kid in range(fe.n)]
    assert all(a.duplicate for a in again), [a.id for a in again if not a.duplicate]
    assert logged(data_dir).keyframes == keyframes  # the resends stored nothing
    return {
        "acked": len(fe.acked),
        "acked_duplicate": sum(a.duplicate for a in fe.acked.values()),
        "failed": len(fe.failed),
        "failed_but_logged": resent_dup,
        "graph_acked": len(fe.graph_acked),
        "graph_failed": len(fe.graph_failed),
    }


@pytest.fixture
def config(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(CONFIG))
    return path


@pytest.fixture
def procs() -> Iterator[list[Proc]]:
    """Processes to kill after the test (whatever happened)."""
    started: list[Proc] = []
    yield started
    for p in reversed(started):
        p.kill()


def _finish(
    name: str,
    fe: FrontEnd,
    thread: threading.Thread,
    watch: Watch,
    data_dir: Path,
    fault: tuple[float, float, str],
    **extra: Any,
) -> dict[str, Any]:
    """Join the front-end, check everything, print the numbers.

    ``fault`` is (when it hit, when it ended: the restart was started or the link healed, the
    call in flight when it hit); ``first_ack_after_s`` and ``seen_up_after_s`` count from its
    end, ``seen_down_after_ms`` from its start.
    """
    t_fault, t_back, in_flight = fault
    thread.join(120)
    assert not thread.is_alive(), f"a call hung: {fe.current}"
    assert set(fe.acked) | set(fe.failed) == set(range(fe.n))  # each returned or raised
    if fe.ngm.retry.budget_s > t_back - t_fault:
        assert not fe.failed, f"raised within the {fe.ngm.retry.budget_s} s budget: {fe.failed}"
    numbers = _settle(fe.ngm, fe, data_dir)
    states = watch.states()
    assert states[0] is True and False in states and states[-1] is True, watch.events
    numbers = {
        "fault_s": round(t_back - t_fault, 2),
        "in_flight": in_flight,
        "first_ack_after_s": round(fe.first_ack_after(t_back), 2),
        "seen_down_after_ms": round(watch.first(False, t_fault) * 1000),
        "seen_up_after_s": round(watch.first(True, t_back), 2),
        "longest_step_s": round(fe.longest_step_s, 2),
        "failed_ids": sorted(fe.failed),
        **numbers,
        **extra,
    }
    print(f"\n{name}: {numbers}")
    watch.handle.undeclare()
    return numbers


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_service_restart_mid_ingest_loses_and_doubles_nothing(
    tmp_path: Path, config: Path, frames: list, procs: list[Proc]
) -> None:
    """SIGKILL the service (its own router) mid-stream, start it again on the same port and
    data dir; the default 30 s budget rides it out."""
    data_dir, log = tmp_path / "data", tmp_path / "serve.log"
    endpoint = _endpoint(free_loopback_port())
    procs.append(serve(config, data_dir, log, listen=endpoint))
    ngm = _connect(endpoint, timeout_s=10.0)
    try:
        watch, fe = Watch(ngm), FrontEnd(ngm, frames)
        thread = fe.start()
        fe.wait_acked(FAULT_AFTER)
        t_kill, in_flight = time.monotonic(), fe.current
        procs[-1].kill()
        procs.append(serve(config, data_dir, log, listen=endpoint))
        # the outage lasts until the new process is ready: first_ack_after_s measures it
        fault = (t_kill, time.monotonic(), in_flight)
        _finish("service restart", fe, thread, watch, data_dir, fault)
    finally:
        ngm.close()


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_router_restart_mid_ingest_loses_and_doubles_nothing(
    tmp_path: Path, config: Path, frames: list, procs: list[Proc]
) -> None:
    """A separate router that both the service (client mode) and the front-end joined is
    SIGKILLed mid-stream and started again on the same port 1 s later."""
    data_dir, log = tmp_path / "data", tmp_path / "serve.log"
    endpoint = _endpoint(free_loopback_port())
    procs.append(router(endpoint, tmp_path / "router.log"))
    procs.append(serve(config, data_dir, log, connect=endpoint))
    ngm = _connect(endpoint, timeout_s=10.0)
    try:
        watch, fe = Watch(ngm), FrontEnd(ngm, frames)
        thread = fe.start()
        fe.wait_acked(FAULT_AFTER)
        t_kill, in_flight = time.monotonic(), fe.current
        procs[0].kill()
        time.sleep(1.0)  # an outage, not just a blip
        procs[0] = router(endpoint, tmp_path / "router.log")
        fault = (t_kill, time.monotonic(), in_flight)
        _finish("router restart", fe, thread, watch, data_dir, fault)
    finally:
        ngm.close()


@pytest.mark.slow
@pytest.mark.timeout(180)
@pytest.mark.parametrize("budget_s", [30.0, 3.0], ids=["budget_30s", "budget_3s"])
def test_partition_10s_mid_ingest_every_failure_reported(
    tmp_path: Path, config: Path, frames: list, procs: list[Proc], budget_s: float
) -> None:
    """The front-end reaches the service through a proxy that drops the link for 10 s.

    With a 30 s budget nothing raises; with 3 s some calls raise, and exactly those are the
    ones not acknowledged: each is either missing from the log or logged (the link broke
    before the ack came back), and resending it stores it, or is answered duplicate."""
    data_dir, log = tmp_path / "data", tmp_path / "serve.log"
    service_port = free_loopback_port()
    procs.append(serve(config, data_dir, log, listen=_endpoint(service_port)))
    _connect(_endpoint(service_port)).close()  # the service is up before the proxy is used
    proxy = Proxy(service_port)
    ngm = _connect(_endpoint(proxy.port), timeout_s=10.0, ingest_retry_s=budget_s)
    try:
        watch, fe = Watch(ngm), FrontEnd(ngm, frames)
        thread = fe.start()
        fe.wait_acked(FAULT_AFTER)
        t_cut, in_flight = time.monotonic(), fe.current
        proxy.cut(replies_lost_s=REPLIES_LOST_S)  # the call in flight is stored, unacknowledged
        time.sleep(PARTITION_S - REPLIES_LOST_S)
        proxy.heal()
        fault = (t_cut, time.monotonic(), in_flight)
        if budget_s < PARTITION_S:
            thread.join(120)
            assert fe.failed, "a 10 s partition and a 3 s budget, yet nothing raised"
            assert all(isinstance(e, NgmUnavailable) for e in fe.failed.values()), fe.failed
            assert all(e.details["retried_s"] >= budget_s for e in fe.failed.values())
            stored = logged(data_dir).keyframes
            assert set(range(fe.n)) - set(stored) <= set(fe.failed)  # nothing lost unreported
        name = f"partition {PARTITION_S:.0f} s, budget {budget_s:.0f} s"
        extra = {"links_cut": proxy.cut_links, "reconnects_refused": proxy.refused}
        numbers = _finish(name, fe, thread, watch, data_dir, fault, **extra)
        # the call in flight reached the log but not its ack: resent, it is a duplicate
        lost_ack = "failed_but_logged" if budget_s < PARTITION_S else "acked_duplicate"
        assert numbers[lost_ack] >= 1, numbers
    finally:
        ngm.close()
        proxy.close()


def test_ingest_retry_budget_bounds_the_resends_by_time(zrouter: str) -> None:
    """No service: an ingest call is resent until ``ingest_retry_s``, then raises, saying so."""
    args = (0, np.zeros((4, 4, 3), np.uint8), np.ones((4, 4), np.float32))
    K = {"fx": 4, "fy": 4, "cx": 1.5, "cy": 1.5, "width": 4, "height": 4}
    with NgmClient.connect(zrouter, ingest_retry_s=0.6) as ngm:
        t0 = time.monotonic()
        with pytest.raises(NgmUnavailable) as info:
            ngm.add_keyframe(*args, K, np.eye(4))
        elapsed = time.monotonic() - t0
    assert 0.6 <= elapsed < 3.0, elapsed
    assert info.value.details["attempts"] >= 4  # 50, 100, 200, 400 ms apart, last at 0.6 s
    assert info.value.details["retried_s"] >= 0.6
    with NgmClient.connect(zrouter, ingest_retries=2, ingest_retry_s=60.0) as ngm:
        t0 = time.monotonic()
        with pytest.raises(NgmUnavailable) as info:
            ngm.add_keyframe(*args, K, np.eye(4))
    assert info.value.details["attempts"] == 2 and time.monotonic() - t0 < 2.0


def test_watch_service_reports_absent_up_and_gone(zrouter: str, make_service: Any) -> None:
    """The state now (no service: False), then a start (True) and a clean stop (False)."""
    with NgmClient.connect(zrouter) as ngm:
        events: list[bool] = []
        handle = ngm.watch_service(events.append)
        assert events == [False]
        svc = make_service()
        ngm.wait_until_ready(30.0)
        deadline = time.monotonic() + 5
        while events != [False, True]:
            assert time.monotonic() < deadline, events
            time.sleep(0.01)
        svc.close()
        while events != [False, True, False]:
            assert time.monotonic() < deadline + 5, events
            time.sleep(0.01)
        handle.undeclare()
    # a fresh client (a second watcher on the same session just after the stop may be handed
    # a stale token by Zenoh's history: see watch_service)
    with NgmClient.connect(zrouter) as other:
        late: list[bool] = []
        other.watch_service(late.append).undeclare()
        assert late == [False]
