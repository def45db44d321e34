"""Shared helpers of the benchmark scripts: timing, device naming, result tables."""

from __future__ import annotations

import json
import platform
import statistics
import subprocess
import time
from pathlib import Path
from typing import Callable

import warp as wp


def device_name(device: str) -> str:
    """Human name of a Warp device: the GPU model, or the CPU model."""
    d = wp.get_device(device)
    if d.is_cuda:
        return d.name
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + " (1 thread)"
    except OSError:
        pass
    return platform.processor() or "cpu"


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
