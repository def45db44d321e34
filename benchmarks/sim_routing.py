"""A discrete-event model of the service's pipeline workers, to compare routing policies.

P workers each run one batch at a time: a batch takes every job queued when it starts and costs
``fixed + per_clip * b`` ms (times a uniform factor within +-``noise``; a share ``--tail-share`` of
batches takes longer still, by an exponential factor of mean ``--tail-mean``: the service's second
render passes and turns on a shared GPU). ``conc`` closed-loop clients
each send a job, wait for its answer plus ``overhead`` ms (the HTTP process, the transfer, the
client: ~0.7-1.3x of it), then send the next. Policies:

* ``jobs``: the worker holding the fewest jobs (running or queued), ties at random: join the
  shortest queue, the service's routing up to session 17;
* ``wait``: the worker expected to answer soonest, by the service's own
  :func:`puzzles_warp.server.forecast.expected_wait` over exact queue lengths (what is left of its
  batch, then one batch of its queue and the new job; a batch past its expected end is expected
  to run ``--overdue`` of its lateness more, by default ``forecast.OVERDUE_FACTOR``), from the router's own
  estimates of the costs (``--est-fixed``, ``--est-per-clip``; default: the mean batch's, tails
  included).

    python benchmarks/sim_routing.py [--workers 5] [--levels 24,32,40] [--fixed 7 --per-clip 2.3]

Prints clips/s, p50 and p99 ms per policy and concurrency (latency includes the overhead).
"""

from __future__ import annotations

import argparse
import heapq
import random

from puzzles_warp.server import forecast


def simulate(policy: str, *, workers: int, conc: int, fixed: float, per_clip: float, overhead: float,
             noise: float, est_fixed: float, est_per_clip: float, seconds: float, seed: int,
             tail_share: float = 0.0, tail_mean: float = 0.0,
             overdue: float = forecast.OVERDUE_FACTOR) -> tuple[float, float, float]:
    rnd = random.Random(seed)
    queued: list[list[float]] = [[] for _ in range(workers)]
    running = [0] * workers
    shared = [0.0] * (workers * forecast.SLOTS)  # what the workers publish (forecast.Forecast's entries)
    events: list[tuple[float, int, int, list[float]]] = []  # (time, order, worker or -1 for a send, jobs)
    order = 0
    warm, horizon = 2000.0, seconds * 1000.0
    latencies: list[float] = []

    def start(w: int, now: float) -> None:
        nonlocal order
        batch, queued[w] = queued[w], []
        running[w] = len(batch)
        shared[w * forecast.SLOTS:w * forecast.SLOTS + 2] = [now + est_fixed + est_per_clip * len(batch), len(batch)]
        cost = (fixed + per_clip * len(batch)) * (1.0 + noise * (2.0 * rnd.random() - 1.0))
        if tail_share and rnd.random() < tail_share:
            cost *= 1.0 + rnd.expovariate(1.0 / tail_mean)
        order += 1
        heapq.heappush(events, (now + cost, order, w, batch))

    def route(now: float) -> int:
        if policy == "jobs":
            held = [len(queued[w]) + running[w] for w in range(workers)]
            least = min(held)
            return rnd.choice([w for w in range(workers) if held[w] == least])
        scores = [forecast.expected_wait(shared, w, len(queued[w]) + running[w], now, est_fixed, est_per_clip,
                                         overdue=overdue) for w in range(workers)]
        return scores.index(min(scores))

    for _ in range(conc):
        order += 1
        heapq.heappush(events, (rnd.random() * overhead, order, -1, []))
    while events:
        now, _, w, batch = heapq.heappop(events)
        if now > horizon:
            break
        if w < 0:  # a client sends a job
            target = route(now)
            queued[target].append(now)
            if not running[target]:
                start(target, now)
            continue
        for sent in batch:  # a batch ends: its clients get their answers, then send again
            if now > warm:
                latencies.append(now - sent + overhead)
            order += 1
            heapq.heappush(events, (now + overhead * (0.7 + 0.6 * rnd.random()), order, -1, []))
        running[w] = 0
        shared[w * forecast.SLOTS:w * forecast.SLOTS + 2] = [0.0, 0.0]  # (idle: Forecast.finished)
        if queued[w]:
            start(w, now)
    latencies.sort()
    n = len(latencies)
    return n / ((horizon - warm) / 1000.0), latencies[n // 2], latencies[int(n * 0.99)]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=5)
    ap.add_argument("--levels", default="24,32,40")
    ap.add_argument("--fixed", type=float, default=7.0, help="a batch's fixed cost, ms")
    ap.add_argument("--per-clip", type=float, default=2.3, help="a batch's cost per clip, ms")
    ap.add_argument("--overhead", type=float, default=9.0, help="a request's time outside the workers, ms")
    ap.add_argument("--noise", type=float, default=0.15)
    ap.add_argument("--tail-share", type=float, default=0.0, help="share of batches with a long tail")
    ap.add_argument("--tail-mean", type=float, default=0.8, help="their mean extra, a fraction of the batch")
    ap.add_argument("--overdue", type=float, default=forecast.OVERDUE_FACTOR, help="default: forecast.OVERDUE_FACTOR")
    ap.add_argument("--est-fixed", type=float, default=None)
    ap.add_argument("--est-per-clip", type=float, default=None)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args(argv)
    mean = 1.0 + args.tail_share * args.tail_mean  # (the batches a worker's fitted model averages)
    est_fixed = args.fixed * mean if args.est_fixed is None else args.est_fixed
    est_per_clip = args.per_clip * mean if args.est_per_clip is None else args.est_per_clip
    print("| conc | policy | clips/s | p50 ms | p99 ms |\n|---|---|---|---|---|")
    for conc in (int(x) for x in args.levels.split(",")):
        for policy in ("jobs", "wait"):
            runs = [simulate(policy, workers=args.workers, conc=conc, fixed=args.fixed, per_clip=args.per_clip,
                             overhead=args.overhead, noise=args.noise, est_fixed=est_fixed, est_per_clip=est_per_clip,
                             seconds=args.seconds, seed=s, tail_share=args.tail_share, tail_mean=args.tail_mean,
                             overdue=args.overdue) for s in range(args.seeds)]
            mean = [sum(r[k] for r in runs) / len(runs) for k in range(3)]
            print(f"| {conc} | {policy} | {mean[0]:.0f} | {mean[1]:.1f} | {mean[2]:.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
