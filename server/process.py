"""Run the service as a child process on a free loopback port (tests, the load generator).

The child is exactly ``python -m puzzles_warp.server --host 127.0.0.1 --port N ...``; its output
goes to a log file that :meth:`ServerProcess.log` reads back.
"""

from __future__ import annotations

import os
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


class ServerProcess:
    """A server child process.

    Args:
        args: extra command-line options (``["--device", "cpu", "--queue-size", "1"]``).
        env: extra environment variables.
        command: replaces ``[python, -m, puzzles_warp.server, --host, 127.0.0.1, --port, N]``
            entirely (the port then comes from ``env``, e.g. ``PUZZLES_WARP_PORT``).
        port: the port, when ``command`` is given (default: a free one, put in the URL).
    """

    def __init__(self, args: Sequence[str] = (), *, env: Mapping[str, str] | None = None,
                 command: Sequence[str] | None = None, port: int | None = None):
        self.port = port or free_port()
        if command is None:
            command = [sys.executable, "-m", "puzzles_warp.server", "--host", "127.0.0.1", "--port", str(self.port), *args]
        self.command = list(command)
        self.env = {**os.environ, **(env or {})}
        self.url = f"http://127.0.0.1:{self.port}"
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

    def wait_ready(self, timeout: float) -> None:
        """Poll /readyz until it answers 200 (raises with the log on timeout or exit)."""
        end = time.monotonic() + timeout
        with httpx.Client(timeout=2.0) as c:
            while time.monotonic() < end:
                if self.proc is not None and self.proc.poll() is not None:
                    raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log()}")
                try:
                    r = c.get(self.url + "/readyz")
                    if r.status_code == 200:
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
