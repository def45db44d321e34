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
