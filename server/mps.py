"""A CUDA MPS control daemon of one server's own (``--cuda-mps``).

Several processes on one GPU (the pipeline workers, or HTTP processes with pipelines of their own)
each have a CUDA context, and without MPS the GPU runs one context at a time, by time slice. Under
the Multi-Process Service their kernels share the GPU at once. The supervisor starts a control
daemon before it spawns any child, with pipe and log directories of its own (so that it neither
uses nor disturbs another daemon on the host), puts them in the environment that the children
inherit, and quits the daemon after the last child has exited.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
from pathlib import Path

log = logging.getLogger("puzzles_warp.server")

CONTROL = "nvidia-cuda-mps-control"
"""The daemon's control program (it ships with the NVIDIA driver)."""
ENV = ("CUDA_MPS_PIPE_DIRECTORY", "CUDA_MPS_LOG_DIRECTORY")
"""Where the daemon and its clients meet, and where it logs."""


class MpsError(RuntimeError):
    """The daemon could not be started."""


class MpsDaemon:
    """A control daemon whose pipe and log directories live under ``root`` (created here).

    Args:
        root: a directory private to this server (removed by the caller after :meth:`stop`).
    """

    def __init__(self, root: Path):
        self.root = Path(root)
        self.env = {ENV[0]: str(self.root / "pipe"), ENV[1]: str(self.root / "log")}
        self._control: str | None = None
        self._saved: dict[str, str | None] = {}

    def start(self) -> None:
        """Start the daemon and point this process's environment (the children's) at it.

        Raises:
            MpsError: the control program is not on PATH, or it failed.
        """
        control = shutil.which(CONTROL)
        if control is None:
            raise MpsError(f"--cuda-mps needs {CONTROL} on PATH (it ships with the NVIDIA driver, not with the "
                           "CUDA runtime image)")
        for d in self.env.values():
            Path(d).mkdir(parents=True, exist_ok=True)
        # -d: the program forks the daemon and returns; the MPS server starts with the first client.
        # Its output goes to a file, not a pipe: a daemon that kept a pipe open would hold run() up.
        errors = self.root / "control-start.txt"
        try:
            with open(errors, "w+b") as out:
                proc = subprocess.run([control, "-d"], env={**os.environ, **self.env}, stdin=subprocess.DEVNULL,
                                      stdout=out, stderr=out, timeout=60)
        except (OSError, subprocess.TimeoutExpired) as e:
            raise MpsError(f"{CONTROL} -d failed: {e}") from None
        if proc.returncode != 0:
            said = errors.read_text(errors="replace").strip()[:500]
            raise MpsError(f"{CONTROL} -d failed ({proc.returncode}): {said}")
        self._control = control
        self._saved = {k: os.environ.get(k) for k in self.env}
        os.environ.update(self.env)
        log.info("CUDA MPS control daemon started for this server's processes (%s=%s)", ENV[0], self.env[ENV[0]])

    def stop(self) -> None:
        """Quit the daemon (it waits for its clients, all gone by now) and restore the environment."""
        if self._control is None:
            return
        control, self._control = self._control, None
        for k, v in self._saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        try:
            proc = subprocess.run([control], input="quit\n", env={**os.environ, **self.env}, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True, timeout=60)
            if proc.returncode != 0:
                log.warning("%s quit failed (%d): %s", CONTROL, proc.returncode, proc.stderr.strip()[:500])
            else:
                log.info("CUDA MPS control daemon stopped")
        except (OSError, subprocess.TimeoutExpired) as e:
            log.warning("%s quit failed: %s", CONTROL, e)
