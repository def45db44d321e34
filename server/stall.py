"""The stall watch: how a process's device workers tell the supervisor, through shared memory,
when their current step started, so that a worker stuck in one (a hung device or driver call) is
seen from outside the process that is stuck (``worker_stall_s``)."""

from __future__ import annotations

from typing import Any

from .settings import Settings


class BatchClock:
    """One child's slot in two arrays shared with the supervisor: when its device workers' oldest
    step still running started (``time.monotonic()``, 0 while none runs) and that step's stall
    limit (:func:`step_limit`, 0: no watch). (The monotonic clock is the machine's, the same in
    every process.) Written by the child's device threads as steps start and batches end, so a child
    stuck in a step needs to run nothing more for the supervisor to see it.
    """

    def __init__(self, starts, limits, index: int):
        self.starts, self.limits, self.index = starts, limits, index

    def set(self, started: float, limit: float) -> None:
        self.limits[self.index] = limit
        self.starts[self.index] = started

    def overdue(self, now: float) -> tuple[float, float] | None:
        """(how long the step has run, its limit) when that is beyond the limit; else None."""
        started, limit = self.starts[self.index], self.limits[self.index]
        if started and over_limit(now - started, limit):
            return now - started, limit
        return None


def over_limit(running_s: float, limit_s: float) -> bool:
    """A step that has run ``running_s`` is stuck under the stall limit ``limit_s`` (0: no watch)."""
    return limit_s > 0 and running_s > limit_s


WARMUP_STALL_S = 900.0
"""The least stall limit of a warm-up, which compiles every kernel on a cold kernel cache (minutes on
a CPU device)."""


def step_limit(settings: Settings, device: str, warming: bool) -> float:
    """How long a step of a worker on ``device`` may run before it counts as stuck (0: no watch):
    ``worker_stall_s`` for the device (:meth:`Settings.stall_limit_s`), and for a warm-up at least
    :data:`WARMUP_STALL_S`."""
    limit = settings.stall_limit_s(device)
    return max(limit, WARMUP_STALL_S) if warming and limit > 0 else limit


def watch_stalls(executor: Any, settings: Settings, clock: BatchClock) -> None:
    """Publish ``executor``'s steps on ``clock`` with their stall limits (its devices are known once
    it has started, which is before its warm-up)."""
    executor.watch_batches(lambda started, warming: clock.set(
        started, step_limit(settings, str(executor.device), warming)))
