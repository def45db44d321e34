"""The garbage collector in a serving process: the startup heap frozen, and the pauses measured.

A serving process holds ~170,000 objects once it has imported FastAPI, pydantic, NumPy and Warp
and made its warm-up clip. A full (generation 2) collection walks all of them, 90-99 ms on the
2-core dev box (84 ms for one seen under load), and it stops every thread of the process: every
request the process holds then waits that long. None of those objects is garbage, so :func:`freeze` moves them out of the
collector's reach once (``gc.freeze``) and later full collections walk only what came after.

:class:`Pauses` measures every collection from a ``gc.callbacks`` hook. The hook only appends to a
deque (no locks: a collection may start while its own thread holds a metric's lock), and the
metrics refresh moves the pauses into the ``puzzles_warp_gc_pause_seconds`` histogram.
"""

from __future__ import annotations

import collections
import gc
import time

_MAX_PENDING = 65_536
"""Pauses kept between two metric refreshes (0.5 s apart with several processes; at each scrape of
one process alone, when the oldest beyond this many are dropped)."""


_frozen = 0


def freeze(collect: bool = True) -> int:
    """Move every object the collector tracks into the permanent generation.

    Args:
        collect: collect first, so that no garbage is frozen (a full collection: call it before the
            process serves). Without it only the objects made since the last freeze are counted and
            spliced into the permanent generation (0.1-0.4 ms after a startup freeze, dev box), fit
            for a process that already serves; whatever cyclic garbage exists then is kept, once.

    Returns:
        How many objects are frozen now (also :func:`frozen`).
    """
    global _frozen
    if collect:
        gc.collect()
    # What is tracked outside the permanent generation (only what came since the last freeze),
    # counted here: gc.get_freeze_count walks every frozen object (see frozen()).
    _frozen += len(gc.get_objects())
    gc.freeze()
    return _frozen


def frozen() -> int:
    """How many objects the last :func:`freeze` left frozen (0 before any). Not
    ``gc.get_freeze_count``, which walks every frozen object: ~170,000 of them scattered over the
    heap took 14-17 ms with cold caches (dev box), the GIL held throughout; py-spy found it at 3-5 %
    of a serving process's samples when the metrics refresh called it twice a second."""
    return _frozen


class Pauses:
    """Durations of this process's collections, by generation, until :meth:`take` hands them over.

    One instance per process is installed by :func:`pauses`; several apps in one process (tests)
    share it, and whichever refreshes first records the pauses.
    """

    def __init__(self) -> None:
        self._pending: collections.deque[tuple[int, float]] = collections.deque(maxlen=_MAX_PENDING)
        self._start = 0.0

    def _hook(self, phase: str, info: dict) -> None:
        # Collections do not nest and run under the GIL, so one start time suffices.
        if phase == "start":
            self._start = time.perf_counter()
        else:
            self._pending.append((int(info.get("generation", 0)), time.perf_counter() - self._start))

    def take(self) -> list[tuple[int, float]]:
        """The ``(generation, seconds)`` pauses since the last call, oldest first."""
        out = []
        while True:
            try:
                out.append(self._pending.popleft())
            except IndexError:
                return out


_PAUSES: Pauses | None = None


def pauses() -> Pauses:
    """This process's pause recorder, installed into ``gc.callbacks`` on first use."""
    global _PAUSES
    if _PAUSES is None:
        _PAUSES = Pauses()
        gc.callbacks.append(_PAUSES._hook)
    return _PAUSES
