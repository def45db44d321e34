"""When each pipeline worker will be free: what the HTTP processes route jobs by.

A pipeline worker publishes, in an array shared with every HTTP process, when the batch it runs is
expected to end, how many jobs that batch holds, and the cost model it has learned from its own
batches (a batch of ``b`` clips takes about ``fixed + per_clip * b`` seconds, fitted by
exponentially weighted least squares). An HTTP process sends a job to the worker that would answer
it soonest (:func:`expected_wait`): the rest of the batch running there, then one batch of the jobs
it holds queued plus this one, costed by the workers' mean model (:func:`mean_costs`; the workers
run on one kind of device, so their models differ by noise, and idle workers then tie and take
turns rather than one of them taking every job of a quiet service).

Counting jobs alone (join the shortest queue) sends a job to a worker that has just begun a batch
rather than to one about to finish a larger one, and each batch's fixed host cost makes that wait
long. In a model of the service (``benchmarks/sim_routing.py``: 5 workers, batches of
``7 + 2.3 b`` ms, 24-40 closed-loop clients) routing by expected wait made 7-12 % more clips a
second at 3 ms lower median and p99 latency, and stayed ahead with the model's costs off by a
factor of two; with heavy-tailed batch times, 5-8 % more at a little more p99 (:data:`OVERDUE_FACTOR`).
"""

from __future__ import annotations

from typing import Any

SLOTS = 4
"""Entries a worker has in the shared array: batch end expected (``time.monotonic()``, 0 while
idle), the jobs of that batch not answered yet, the fixed and the per-clip cost of a batch (seconds)."""
_END, _RUNNING, _FIXED, _PER_CLIP = range(SLOTS)

OVERDUE_FACTOR = 0.5
"""A batch this much of its lateness from its end: batch times are heavy-tailed (a second render
pass, a third, another process's turn on the GPU), so one already late is likely to run on, and
counting it as ending any moment sends it every new job meanwhile. (``benchmarks/sim_routing.py
--tail-share 0.2``, a fifth of the batches 80 % longer on average: routing by wait then made 5-8 %
more clips a second than by jobs held, at 0.4-2 ms more p99 at the same concurrency; 3-4.4 ms
more with 0.)"""
DEFAULT_FIXED_S = 0.010
"""The fixed cost of a batch assumed until a worker has measured its own (a batch of 8 views of
224x224 on an H100 host: 7-10 ms)."""
DEFAULT_PER_CLIP_S = 0.003
"""The cost of each clip of a batch assumed until measured (2-3 ms on an H100 host)."""


def make_shared(ctx: Any, count: int) -> Any:
    """The shared array of ``count`` workers (``ctx``: the multiprocessing context of the children)."""
    return ctx.RawArray("d", count * SLOTS)


SHARE_BOUNDS = (0.1, 0.9)
"""The per-clip part of a batch's mean cost that a model of batches of one size keeps, at least and
at most (the defaults: 0.23 for a batch of 1, 0.6 for 5)."""


class CostModel:
    """``seconds ~ fixed + per_clip * jobs`` over a worker's recent batches (each batch's weight
    decays by ``decay`` per later batch, so the model follows a host that slows down or speeds up).

    With batches all of one size the slope is not identifiable: the model then keeps its previous
    split of the mean (at first, that of the defaults)."""

    def __init__(self, fixed_s: float = DEFAULT_FIXED_S, per_clip_s: float = DEFAULT_PER_CLIP_S, decay: float = 0.97):
        self.fixed_s, self.per_clip_s, self.decay = float(fixed_s), float(per_clip_s), float(decay)
        self._w = self._b = self._bb = self._t = self._bt = 0.0

    def observe(self, jobs: int, seconds: float) -> None:
        d, b, t = self.decay, float(jobs), float(seconds)
        self._w = d * self._w + 1.0
        self._b = d * self._b + b
        self._bb = d * self._bb + b * b
        self._t = d * self._t + t
        self._bt = d * self._bt + b * t
        mean_b, mean_t = self._b / self._w, self._t / self._w
        var_b = self._bb / self._w - mean_b * mean_b
        if var_b > 0.05 * max(mean_b, 1.0):  # sizes spread enough to tell the two costs apart
            slope = (self._bt / self._w - mean_b * mean_t) / var_b
            # (clamped: a cost is never negative, and noise must not make a batch look free)
            slope = min(max(slope, 0.0), mean_t / max(mean_b, 1.0))
            self.per_clip_s, self.fixed_s = slope, mean_t - slope * mean_b
        else:
            share = self.per_clip_s * mean_b / max(self.fixed_s + self.per_clip_s * mean_b, 1e-12)
            # (kept off 0 and 1: a split that lost one of its costs to noise would keep it lost
            # for as long as the batches stay of one size)
            share = min(max(share, SHARE_BOUNDS[0]), SHARE_BOUNDS[1])
            self.per_clip_s = share * mean_t / max(mean_b, 1.0)
            self.fixed_s = mean_t - self.per_clip_s * mean_b

    def predict(self, jobs: int) -> float:
        return self.fixed_s + self.per_clip_s * jobs


class Forecast:
    """A pipeline worker's entries in the shared array, written by its worker thread alone
    (:class:`~puzzles_warp.server.executor.ThreadExecutor`'s ``forecast``)."""

    def __init__(self, shared: Any, index: int, model: CostModel | None = None):
        self.shared, self.base = shared, index * SLOTS
        self.model = model or CostModel()
        self._publish_model()
        self.shared[self.base + _END] = 0.0
        self.shared[self.base + _RUNNING] = 0.0

    def started(self, jobs: int, now: float) -> None:
        """A batch of ``jobs`` began at ``now`` (``time.monotonic()``)."""
        self.shared[self.base + _RUNNING] = float(jobs)
        self.shared[self.base + _END] = now + self.model.predict(jobs)

    def unanswered(self, jobs: int) -> None:
        """``jobs`` of the running batch are not answered yet (the HTTP processes' count of the jobs
        this worker holds drops as each is answered: the rest of what it holds is queued)."""
        self.shared[self.base + _RUNNING] = float(jobs)

    def finished(self, jobs: int, seconds: float, typical: bool = True) -> None:
        """That batch is over (every job answered), after ``seconds``; ``typical``: False for a batch
        that also prepared a scene on the device (tens of ms: a worker's first batches for a scene),
        which does not train the model (one would make the worker look slow for its next hundred)."""
        self.shared[self.base + _END] = 0.0
        self.shared[self.base + _RUNNING] = 0.0
        if typical:
            self.model.observe(jobs, seconds)
            self._publish_model()

    def _publish_model(self) -> None:
        self.shared[self.base + _FIXED] = self.model.fixed_s
        self.shared[self.base + _PER_CLIP] = self.model.per_clip_s


def costs(shared: Any, index: int) -> tuple[float, float]:
    """Worker ``index``'s published batch costs (fixed, per clip), or the defaults before it has any."""
    fixed, per_clip = shared[index * SLOTS + _FIXED], shared[index * SLOTS + _PER_CLIP]
    if fixed <= 0.0 and per_clip <= 0.0:  # not published yet (a worker still starting)
        return DEFAULT_FIXED_S, DEFAULT_PER_CLIP_S
    return fixed, per_clip


def mean_costs(shared: Any, indices: Any) -> tuple[float, float]:
    """The mean of workers' batch costs (fixed, per clip)."""
    pairs = [costs(shared, i) for i in indices] or [(DEFAULT_FIXED_S, DEFAULT_PER_CLIP_S)]
    return sum(p[0] for p in pairs) / len(pairs), sum(p[1] for p in pairs) / len(pairs)


def expected_wait(shared: Any, index: int, held: int, now: float, fixed: float, per_clip: float,
                  overdue: float = OVERDUE_FACTOR) -> float:
    """Seconds until worker ``index`` would answer one more job, given the ``held`` jobs it has
    (running, queued or on their way): what is left of its running batch (by its own forecast),
    then one batch of its queued jobs and this one (at ``fixed + per_clip * jobs``); a batch past its
    expected end is taken to run ``overdue`` times its lateness more. (The entries
    are read without a lock: a mix of two updates only makes one routing choice a little worse.)"""
    base = index * SLOTS
    end, running = shared[base + _END], shared[base + _RUNNING]
    if end > 0.0:
        left = end - now
        if left < 0.0:  # overdue: the late batches are the long ones (see OVERDUE_FACTOR)
            left *= -overdue
        return left + fixed + per_clip * (max(held - int(running), 0) + 1)
    return fixed + per_clip * (held + 1)
