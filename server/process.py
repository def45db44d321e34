"""Run the service as a child process on a free loopback port (tests, the load generator).

The child is exactly ``python -m puzzles_warp.server --host 127.0.0.1 --port N ...``; its output
goes to a log file that :meth:`ServerProcess.log` reads back. With ``port=0`` the server picks the
port, and it is read back from the ``Uvicorn running on ...`` line of the log.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Mapping, Sequence

import httpx


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


_BOUND = re.compile(r"Uvicorn running on https?://(?:\[[^\]]*\]|[^\s:]+):(\d+)")


def _count_option(name: str, args: Sequence[str], env: Mapping[str, str], default: int) -> int:
    """An integer option the server will run with (command line, else environment, else default)."""
    value = env.get("PUZZLES_WARP_" + name.upper().replace("-", "_")) or str(default)
    for i, a in enumerate(args):
        if a == f"--{name}" and i + 1 < len(args):
            value = args[i + 1]
        elif a.startswith(f"--{name}="):
            value = a.split("=", 1)[1]
    try:
        return max(default, int(value))
    except ValueError:
        return default


class ServerProcess:
    """A server child process.

    Args:
        args: extra command-line options (``["--device", "cpu", "--queue-size", "1"]``).
        env: extra environment variables.
        command: replaces ``[python, -m, puzzles_warp.server, --host, 127.0.0.1, --port, N]``
            entirely (the port then comes from ``env``, e.g. ``PUZZLES_WARP_PORT``).
        port: the port (default: a free one, put in the URL). 0: the server binds a port of its
            choice, and :meth:`start` reads it from the log (``port`` and ``url`` are set then;
            uvicorn logs that line at level info, so keep ``--log-level`` at info or debug).
        workers: HTTP worker processes to wait for: :meth:`wait_ready` returns once this many
            distinct ``X-Worker-Pid`` have answered /readyz with 200 (default: ``--http-workers``
            of ``args`` or ``env``, else 1). With ``--pipeline-workers`` P, each of those answers
            must also list P ready pipeline workers.
    """

    def __init__(self, args: Sequence[str] = (), *, env: Mapping[str, str] | None = None,
                 command: Sequence[str] | None = None, port: int | None = None, workers: int | None = None):
        self.port: int | None = free_port() if port is None else (port or None)
        self.env = {**os.environ, **(env or {})}
        if command is None:
            command = [sys.executable, "-m", "puzzles_warp.server", "--host", "127.0.0.1", "--port", str(self.port or 0),
                       *args]
        self.command = list(command)
        self.workers = workers if workers is not None else _count_option("http-workers", args, self.env, 1)
        self.pipeline_workers = _count_option("pipeline-workers", args, self.env, 0)
        self.url: str | None = None if self.port is None else f"http://127.0.0.1:{self.port}"
        self.ready_pids: set[int] = set()
        """The X-Worker-Pid values seen ready by :meth:`wait_ready` (several HTTP workers)."""
        self.proc: subprocess.Popen | None = None
        self._log = tempfile.NamedTemporaryFile(prefix="puzzles-warp-server-", suffix=".log", delete=False)
        self.log_path = Path(self._log.name)

    def start(self, ready_timeout: float = 120.0) -> "ServerProcess":
        self.proc = subprocess.Popen(self.command, env=self.env, stdout=self._log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL)
        try:
            self.wait_ready(ready_timeout)
        except BaseException:
            self.stop(timeout=10)
            raise
        return self

    def bound_port(self) -> int | None:
        """The port in the server's ``Uvicorn running on ...`` log line, once it is there."""
        m = _BOUND.search(self.log())
        return None if m is None else int(m.group(1))

    def wait_ready(self, timeout: float) -> None:
        """Poll /readyz until it answers 200 (raises with the log on timeout or exit). With several
        HTTP workers every poll is a new connection, so that it reaches each child in turn, until
        ``workers`` distinct ones have answered 200."""
        end = time.monotonic() + timeout
        # One connection per poll with several children (a kept-alive one stays with one child).
        kwargs = {"limits": httpx.Limits(max_keepalive_connections=0)} if self.workers > 1 else {}
        with httpx.Client(timeout=2.0, **kwargs) as c:
            while time.monotonic() < end:
                if self.proc is not None and self.proc.poll() is not None:
                    raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
                if self.url is None:
                    self.port = self.bound_port()
                    if self.port is None:
                        time.sleep(0.1)
                        continue
                    self.url = f"http://127.0.0.1:{self.port}"
                try:
                    r = c.get(self.url + "/readyz")
                    if r.status_code == 200 and self.pipeline_workers:
                        listed = r.json().get("workers", [])
                        if sum(1 for w in listed if w.get("ready")) < self.pipeline_workers:
                            time.sleep(0.1)
                            continue
                    if r.status_code == 200:
                        if self.workers <= 1 and not self.pipeline_workers:
                            return
                        self.ready_pids.add(int(r.headers["x-worker-pid"]))
                        if len(self.ready_pids) >= self.workers:
                            return
                    if r.status_code == 503 and r.json().get("error", {}).get("code") in ("warmup_failed",
                                                                                           "no_healthy_worker"):
                        raise RuntimeError(f"server warm-up failed:\n{self.log()}")
                except (httpx.TransportError, ValueError):
                    pass
                time.sleep(0.1)
        raise TimeoutError(f"server not ready after {timeout} s:\n{self.log()}")

    def signal(self, sig: int = signal.SIGTERM) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)

    def stop(self, timeout: float = 30.0) -> int | None:
        """SIGTERM, wait; SIGKILL if it does not exit in time. Returns the exit status."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode

    def log(self) -> str:
        self._log.flush()
        return self.log_path.read_text(errors="replace")

    def close(self) -> None:
        self.stop()
        self._log.close()
        try:
            self.log_path.unlink()
        except OSError:
            pass

    def __enter__(self) -> "ServerProcess":
        return self.start() if self.proc is None else self

    def __exit__(self, *exc) -> None:
        self.close()
