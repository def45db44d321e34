"""Waiting on benchmark child processes (no Warp import: the load generator uses it too)."""

from __future__ import annotations

import queue as queue_mod
import time


def collect(queue, children, timeout: float) -> list:
    """One item from each child through ``queue``, failing fast (not after ``timeout`` seconds)
    when a child died before sending its item.

    Raises:
        RuntimeError: a child exited with an error, or the timeout passed.
    """
    out, end = [], time.monotonic() + timeout
    while len(out) < len(children):
        try:
            out.append(queue.get(timeout=0.5))
        except queue_mod.Empty:
            dead = [ch.exitcode for ch in children if ch.exitcode not in (None, 0)]
            if dead or time.monotonic() > end:
                raise RuntimeError(f"benchmark processes failed (exit codes {dead}) or timed out") from None
    return out


def run_together(children, ready, start, result, duration: float) -> list:
    """Start ``children`` (processes that put their index on ``ready`` once warm, wait for the
    ``start`` event, then put one result on ``result``), start them together once all are warm,
    and return their results; children still warming up when something fails are terminated."""
    for p in children:
        p.start()
    try:
        collect(ready, children, 600)
        start.set()
        res = collect(result, children, 600 + duration)
    finally:
        for p in children:
            if p.is_alive() and not start.is_set():
                p.terminate()
    for p in children:
        p.join(timeout=60)
    return res
