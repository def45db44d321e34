"""The stall watch: how a process's device workers tell the supervisor, through shared memory,
when their current step started, so that a worker stuck in one (a hung device or driver call) is
seen from outside the process that is stuck (``worker_stall_s``)."""

from __future__ import annotations

from typing import Any

from .settings import Settings


class BatchClock:
    """One child's slot in two arrays shared with the supervisor: when its device workers' oldest
    step still running started (``time.monotonic()``, 0 while none runs) and the stall limit of its
    devices (``worker_stall_s``, 0: no watch). (The monotonic clock is the machine's, the same in
    every process.) Written by the child's device threads as steps start and batches end, so a child
    stuck in a step needs to run nothing more for the supervisor to see it.
    """

    def __init__(self, starts, limits, index: int):
        self.starts, self.limits, self.index = starts, limits, index

    def set(self, started: float, limit: float) -> None:
        self.limits[self.index] = limit
        self.starts[self.index] = started

    def overdue(self, now: float) -> float | None:
        """How long the step has run, when that is beyond the limit; else None."""
        started, limit = self.starts[self.index], self.limits[self.index]
        if started and limit > 0 and now - started > limit:
            return now - started
        return None


def watch_stalls(executor: Any, settings: Settings, clock: BatchClock) -> None:
    """Publish ``executor``'s steps on ``clock`` with its devices' stall limit (known once it has
    started, which is before its first batch)."""
    executor.watch_batches(lambda started: clock.set(started, settings.stall_limit_s(str(executor.device))))
