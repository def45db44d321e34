"""The garbage-collector policy of a serving process (``server/heap.py``)."""

from __future__ import annotations

import asyncio
import gc
import json
import subprocess
import sys

from puzzles_warp.server import heap

_FREEZE = """
import gc, json
from puzzles_warp.server import heap
keep = [{"i": i} for i in range(50_000)]  # live objects, as a serving process's imports are
before = len(gc.get_objects())
frozen = heap.freeze()
print(json.dumps({"before": before, "frozen": frozen, "after": len(gc.get_objects())}))
"""


def test_freeze_moves_the_live_heap_out_of_the_collectors_reach():
    # In a child: frozen objects are never collected, and this test process must not keep its own.
    out = subprocess.run([sys.executable, "-c", _FREEZE], capture_output=True, text=True, check=True, timeout=120)
    counts = json.loads(out.stdout.strip().splitlines()[-1])
    assert counts["before"] > 50_000 and counts["frozen"] >= 50_000
    # What a later collection walks: only what the print itself made.
    assert counts["after"] < 5_000, counts


def test_pauses_are_recorded_by_generation_until_taken():
    p = heap.pauses()
    assert heap.pauses() is p  # one hook per process
    p.take()
    gc.collect(0)
    gc.collect(2)
    got = p.take()
    gens = [g for g, _ in got]
    assert 0 in gens and 2 in gens, got
    assert all(s >= 0.0 for _, s in got)
    assert gc.callbacks.count(p._hook) == 1


def test_no_freeze_and_no_polling_after_a_failed_warm_up():
    from types import SimpleNamespace

    from puzzles_warp.server.app import _freeze_when_ready

    before = heap.frozen()
    failed = SimpleNamespace(ready=False, failure="warm-up failed: RuntimeError()")
    asyncio.run(asyncio.wait_for(_freeze_when_ready(failed), 2.0))  # returns instead of polling on
    assert heap.frozen() == before
