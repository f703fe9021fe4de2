"""A real ``ngm-service serve`` subprocess (live benchmarks, soak), always cleaned up.

The service runs exactly as a user starts it (``python -m ngm_service serve`` of this
interpreter, continuous mode, its own embedded Zenoh router on a free loopback port), with
stdout and stderr in ``service.log`` of a fresh temporary folder. Use it as a context manager:
leaving the block (normally, on an exception or on Ctrl-C) stops the process, with SIGINT first
(a clean shutdown), then SIGKILL if it does not exit in time. On failure the log is kept and its
tail is printed.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

START_TIMEOUT_S = 180.0
"""Longest wait for the service to answer status as ready (torch import, numba compile)."""
STOP_TIMEOUT_S = 30.0
"""Longest wait for a clean shutdown before SIGKILL."""
_PR_SET_PDEATHSIG = 1


def free_loopback_port() -> int:
    """A TCP port free on 127.0.0.1 right now (tiny race: the service binds it a moment later)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def child_env(changes: dict[str, str | None] | None) -> dict[str, str]:
    """This process's environment with ``changes`` applied (None removes a variable)."""
    env = dict(os.environ)
    for key, value in (changes or {}).items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    return env


def _quiet(_status: Any) -> None:
    """No note at ready: ``connect`` says it once, with what it does about it."""


def _die_with_parent() -> None:
    # Linux: SIGTERM the service if the benchmark process dies without running its finally
    # (SIGKILL, OOM), so no orphan keeps training on the shared cores. Best effort elsewhere.
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)


class ServiceProcess:
    """``ngm-service serve`` in a subprocess, stopped when the ``with`` block ends.

    Args:
        profile: Settings profile (``--profile``).
        config: Extra settings YAML (``--config``): a file, or a dict of settings written to
            ``<tmp>/settings.yaml``; None: none.
        log: Progress callback (one line per stage), or None.
        extra_args: More ``serve`` arguments.
        prefix: Name prefix of the temporary folder ``tmp`` (the log, the settings, the data
            dir; removed after a clean stop).
        data_dir: Serve with ``--data-dir <tmp>/data`` (``self.data_dir``); else no data dir.
        env: Environment variables to set (a value None removes the variable), e.g. empty
            kernel caches for a first start.
    """

    def __init__(
        self,
        profile: str = "cpu",
        config: Path | dict[str, Any] | None = None,
        log: Callable[[str], None] | None = None,
        extra_args: tuple[str, ...] = (),
        prefix: str = "ngm-live-",
        data_dir: bool = False,
        env: dict[str, str | None] | None = None,
    ) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_loopback_port()}"
        self.tmp = Path(tempfile.mkdtemp(prefix=prefix))
        self.log_path = self.tmp / "service.log"
        self._log = log or (lambda _msg: None)
        cmd = [sys.executable, "-m", "ngm_service", "serve", "--profile", profile]
        if isinstance(config, dict):
            import yaml

            path = self.tmp / "settings.yaml"
            path.write_text(yaml.safe_dump(config, sort_keys=False), encoding="utf-8")
            config = path
        if config is not None:
            cmd += ["--config", str(config)]
        self.data_dir: Path | None = self.tmp / "data" if data_dir else None
        if self.data_dir is not None:
            cmd += ["--data-dir", str(self.data_dir)]
        self.cmd = [*cmd, "--mode", "continuous", "--listen", self.endpoint, *extra_args]
        self.env = child_env(env)
        self.proc: subprocess.Popen[bytes] | None = None
        self.exit_code: int | None = None
        """The service's exit code once stopped (0: clean shutdown)."""
        self.after_bye: str | None = None
        """Once stopped: what it printed after its last line, ``bye`` ("" for a clean exit;
        None: it never said bye)."""

    def __enter__(self) -> ServiceProcess:
        self.start()
        return self

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        self.stop(failed=exc_type is not None)

    def start(self) -> None:
        """Launch the process (returns at once; :meth:`connect` waits for readiness)."""
        with self.log_path.open("wb") as out:  # the child keeps its own descriptor
            self.proc = subprocess.Popen(
                self.cmd,
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=self.env,
                preexec_fn=_die_with_parent if sys.platform == "linux" else None,
            )
        self._log(f"service starting (pid {self.proc.pid}, {self.endpoint}, log {self.log_path})")

    def connect(self, timeout_s: float = START_TIMEOUT_S, full_speed: bool = True) -> Any:
        """Connect a client and wait until the service reports ready and, with ``full_speed``,
        until it no longer warms up (what a benchmark times is the service at full speed; a
        service still warming after ``timeout_s`` is used all the same, with a note).

        Returns:
            ``(client, status)``; close the client before leaving the block.

        Raises:
            RuntimeError: The process exited, or was not ready within ``timeout_s``.
        """
        deadline = time.monotonic() + timeout_s
        client, status = self._connect_ready(timeout_s)
        if full_speed and status.warming:
            from ngm_client import warming_note

            self._log(f"{warming_note(status)}; waiting for full speed")
            status = client.wait_until_warm(max(1.0, deadline - time.monotonic()))
            if status.warming:
                self._log("still warming up: going on with the service as it is")
        return client, status

    def _connect_ready(self, timeout_s: float) -> Any:
        from ngm_client import NgmClient, NgmError

        deadline = time.monotonic() + timeout_s
        client = None
        try:
            while True:
                self._check_alive()
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise RuntimeError(f"service not ready after {timeout_s:.0f} s")
                try:  # short waits, so that a process that died is noticed at once
                    if client is None:
                        client = NgmClient.connect(
                            self.endpoint, connect_timeout_s=min(2.0, remaining), timeout_s=30.0
                        )
                    ready = client.wait_until_ready(min(2.0, remaining), on_warming=_quiet)
                    return client, ready
                except NgmError:
                    continue
        except BaseException:
            if client is not None:
                client.close()
            raise

    def _check_alive(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            raise RuntimeError(f"the service exited with code {self.proc.returncode}")

    def stop(self, failed: bool = False, sig: int = signal.SIGINT) -> None:
        """Stop the process (``sig``, SIGINT by default, then SIGKILL); keep and show the log
        when ``failed``. Sets ``exit_code`` and ``after_bye``."""
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(sig)
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        code = None if proc is None else proc.returncode
        self.exit_code = code
        self.after_bye = self._after_bye()
        if failed:
            print(self.tail(), file=sys.stderr)
            print(f"ngm-service log kept in {self.log_path} (exit code {code})", file=sys.stderr)
        elif code not in (0, None):
            # The numbers are taken by then; an unclean exit is worth a look, not a failure.
            self._log(f"note: service exit code {code} at shutdown (log {self.log_path})")
        else:
            shutil.rmtree(self.tmp, ignore_errors=True)

    def _after_bye(self) -> str | None:
        """What the service printed after its last log line (``... bye``); None without one."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return None
        ends = [i for i, line in enumerate(lines) if line.endswith(" bye")]
        return "\n".join(lines[ends[-1] + 1 :]) if ends else None

    def tail(self, lines: int = 40) -> str:
        """The last ``lines`` lines of the service log."""
        try:
            text = self.log_path.read_text(errors="replace")
        except OSError:
            return "(no service log)"
        return "\n".join(["--- ngm-service log (tail) ---", *text.splitlines()[-lines:]])
