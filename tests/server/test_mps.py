"""``--cuda-mps``: the supervisor's own MPS control daemon, with a stand-in for the control program
(no GPU here): started before the children with private directories the children inherit, quit
after them; a missing program is a clear startup error."""

from __future__ import annotations

import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from puzzles_warp.server.process import ServerProcess
from puzzles_warp.server.settings import Settings

# The stand-in records each call: its arguments, the MPS directories it was given, and what came on
# stdin when it runs as the control prompt (no arguments).
_CONTROL = """#!/bin/sh
input=""
if [ $# -eq 0 ]; then input=$(cat); fi
echo "args=[$*] pipe=$CUDA_MPS_PIPE_DIRECTORY log=$CUDA_MPS_LOG_DIRECTORY input=[$input]" >> "{record}"
"""


def _environ(pid: int) -> dict[str, str]:
    items = Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
    return dict(i.decode().split("=", 1) for i in items if b"=" in i)


@pytest.mark.skipif(not Path("/proc/self/environ").exists(), reason="reads the children's environment from /proc")
def test_the_daemon_starts_before_the_children_and_quits_after_them(tmp_path):
    record = tmp_path / "calls.txt"
    bindir = tmp_path / "bin"
    bindir.mkdir()
    control = bindir / "nvidia-cuda-mps-control"
    control.write_text(_CONTROL.format(record=record))
    control.chmod(control.stat().st_mode | stat.S_IEXEC)
    proc = ServerProcess(["--device", "cpu", "--http-workers", "2", "--pipeline-workers", "1", "--cuda-mps", "--no-warmup"],
                         port=0,
                         env={"PATH": f"{bindir}{os.pathsep}{os.environ['PATH']}"})
    with proc:  # (started on entry)
        (start,) = record.read_text().splitlines()
        m = re.fullmatch(r"args=\[-d\] pipe=(\S+)/pipe log=(\S+)/log input=\[\]", start)
        assert m and m.group(1) == m.group(2) and "puzzles-warp-mps-" in m.group(1), start
        root = Path(m.group(1))
        assert (root / "pipe").is_dir() and (root / "log").is_dir()
        pipeline = [int(p) for p in re.findall(r"started pipeline worker \d+ \(pid (\d+)\)", proc.log())]
        assert len(pipeline) == 1
        for pid in [*proc.ready_pids, *pipeline]:  # every child is a client of this daemon
            env = _environ(pid)
            assert env["CUDA_MPS_PIPE_DIRECTORY"] == str(root / "pipe")
            assert env["CUDA_MPS_LOG_DIRECTORY"] == str(root / "log")
        proc.stop()
        log = proc.log()
    lines = record.read_text().splitlines()
    assert len(lines) == 2 and lines[1] == f"args=[] pipe={root}/pipe log={root}/log input=[quit]", (lines, log[-3000:])
    assert not root.exists()  # removed with the supervisor's other private directories


@pytest.mark.parametrize("control, said", [
    (None, "--cuda-mps needs nvidia-cuda-mps-control on PATH"),
    ("#!/bin/sh\necho 'An instance of this daemon is already running' >&2\nexit 1\n",
     "nvidia-cuda-mps-control -d failed (1): An instance of this daemon is already running"),
])
def test_a_daemon_that_cannot_start_stops_the_server_at_once(tmp_path, control, said):
    bindir = tmp_path / "bin"
    bindir.mkdir()
    if control is not None:
        (bindir / "nvidia-cuda-mps-control").write_text(control)
        (bindir / "nvidia-cuda-mps-control").chmod(0o755)
    env = {**os.environ, "PATH": f"{bindir}{os.pathsep}{Path(sys.executable).parent}"}
    out = subprocess.run([sys.executable, "-m", "puzzles_warp.server", "--device", "cpu", "--http-workers", "2",
                          "--cuda-mps", "--port", "0"], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    assert said in out.stderr and "HTTP worker 0" not in out.stderr  # no child was started


def test_mps_is_for_several_processes():
    with pytest.raises(ValidationError, match="cuda_mps"):
        Settings(cuda_mps=True)
    assert Settings(cuda_mps=True, pipeline_workers=2).cuda_mps and not Settings().cuda_mps
