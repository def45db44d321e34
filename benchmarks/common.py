"""Shared helpers of the benchmark scripts: timing, device naming, result tables."""

from __future__ import annotations

import datetime
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

# (Warp is imported where it is used: the load generator uses these helpers without it.)


def cpu_model() -> str:
    """The host CPU's model name."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "cpu"


def device_name(device: str) -> str:
    """Human name of a Warp device: the GPU model, or the CPU model."""
    import warp as wp

    d = wp.get_device(device)
    return d.name if d.is_cuda else cpu_model() + " (1 thread)"


def gpu_info() -> str:
    """nvidia-smi's name and driver line, or '' without a GPU."""
    try:
        out = subprocess.run(
            ["nvidia-smi", "--query-gpu=name,driver_version,memory.total", "--format=csv,noheader"],
            capture_output=True, text=True, timeout=10,
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def timeit(fn: Callable[[], object], device: str, *, repeat: int = 20, warmup: int = 3, min_time: float = 0.0) -> dict:
    """Median, min and spread of ``fn`` in milliseconds, synchronising the device around each call."""
    import warp as wp

    for _ in range(warmup):
        fn()
    wp.synchronize_device(device)
    times = []
    t_start = time.perf_counter()
    while len(times) < repeat or (time.perf_counter() - t_start) < min_time:
        t0 = time.perf_counter()
        fn()
        wp.synchronize_device(device)
        times.append((time.perf_counter() - t0) * 1e3)
        if len(times) >= 10 * repeat:
            break
    return {
        "median_ms": statistics.median(times),
        "min_ms": min(times),
        "p90_ms": sorted(times)[int(0.9 * (len(times) - 1))],
        "runs": len(times),
    }


def table(rows: list[dict], columns: list[str]) -> str:
    """A markdown table of ``rows`` with ``columns`` (floats to 4 significant digits)."""

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    head = "| " + " | ".join(columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(fmt(r.get(c, "")) for c in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


RESULTS = Path(__file__).resolve().with_name("RESULTS.md")


def add_results_option(ap) -> None:
    """``--results [FILE]``: append this run's tables to FILE (default ``benchmarks/RESULTS.md``)."""
    ap.add_argument("--results", nargs="?", const=str(RESULTS), default=None, metavar="FILE",
                    help="append this run's tables, with the card and the command, to FILE "
                         "(without FILE: benchmarks/RESULTS.md)")
    ap.add_argument("--results-label", default="", metavar="TEXT",
                    help="a word on this run's setting, added to the title of its --results section")


def host_line() -> str:
    """The card (nvidia-smi's line) and the host's CPU model and core count."""
    cpu = cpu_model()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpu = gpu_info()
    return (f"{gpu}; " if gpu else "no GPU; ") + f"host {cpu}, {cores} cores"


def command_line() -> str:
    """How this script was run, as a command to paste (the script relative to the repository)."""
    script = Path(sys.argv[0]).resolve()
    try:
        script = script.relative_to(RESULTS.parents[1])
    except ValueError:
        pass
    return shlex.join(["python", str(script), *sys.argv[1:]])


def append_results(path: str | None, title: str, tables: list[str], note: str = "", label: str = "") -> None:
    """Append a section to the results file ``path`` (nothing when None): ``title`` (and ``label``),
    the date, the card and host, the command, ``note`` and the tables. Earlier sections are left
    as they are."""
    if not path:
        return
    when = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    parts = [f"### {title}{f' ({label})' if label else ''} — {when}", "", f"Card: {host_line()}. Command: `{command_line()}`."]
    if note:
        parts += ["", note]
    for t in tables:
        parts += ["", t]
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a", encoding="utf-8") as f:
        f.write("\n" + "\n".join(parts) + "\n")


def save(path: str | None, payload: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(payload, indent=1, default=str))


def add_surface_option(ap) -> None:
    """``--single-pass-surface``: measure the one-launch surface resolution on the same card."""
    ap.add_argument("--single-pass-surface", action="store_true",
                    help="CUDA: resolve surfaces in one launch (the form before suspects were deferred)")


def apply_surface_option(single_pass: bool) -> None:
    from puzzles_warp.kernels import surface

    surface.DEFER_SUSPECTS_ON_CUDA = not single_pass
