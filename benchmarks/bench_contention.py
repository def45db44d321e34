"""What slows a small batch on a shared host: one probe process times ``scene_clips`` calls.

In the service a pipeline worker's batch of 2-3 clips takes ~15-20 ms (its compute time), about
twice what the same call takes in a process alone on the host (``profile_host.py``). The probe
measures, per call, its wall time, its own CPU time and the wall time it spent in device reads
(``wp.array.numpy`` of a CUDA array, stream and device synchronisations), in these backgrounds:

- ``alone``: nothing else running;
- ``cpuK``: K processes burning host cores with the kind of work a serving process does (small
  NumPy calls and a 2.8 MB copy, the size of a body), and no GPU;
- ``gpuK``: K peer processes making the same calls on the same GPU, each its own CUDA context;
- ``gpuK-mps``: the same under an MPS control daemon of this run's own (needs ``--mps``).

If the CPU burners inflate the probe's CPU time, the host's cores (frequency, caches, memory
bandwidth) are what a worker shares; if the GPU peers inflate its read waits, the GPU's time
slices are.

    python benchmarks/bench_contention.py --device cuda:0 --batch 2 --peers 4,6 --mps
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from children import run_together
from common import add_results_option, append_results, device_name, gpu_info, save, table


def _instrument(waits: list) -> None:
    """Add the wall time of device reads and synchronisations to ``waits[0]`` (outermost call only)."""
    import warp as wp

    depth = [0]

    def timed(fn):
        def wrapper(*a, **k):
            if depth[0]:
                return fn(*a, **k)
            depth[0] += 1
            t = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                waits[0] += time.perf_counter() - t
                depth[0] -= 1
        return wrapper

    numpy_of = wp.array.numpy

    def numpy_timed(self):
        if self.device.is_cpu:
            return numpy_of(self)
        return timed(numpy_of)(self)

    wp.array.numpy = numpy_timed
    wp.synchronize_device = timed(wp.synchronize_device)
    wp.synchronize_stream = timed(wp.synchronize_stream)
    wp.synchronize = timed(wp.synchronize)


def _pipeline(device: str, batch: int, duration: float, index: int, ready, start, result, probe: bool) -> None:
    import warp as wp

    wp.config.quiet = True
    waits = [0.0]
    if probe:
        _instrument(waits)
    from puzzles_warp import Augmentor, ClipParams
    from puzzles_warp.samples import sample_frames

    aug = Augmentor(device)
    scene = aug.scene(sample_frames(1, 480, 640))
    params = ClipParams(num_views=8, resolution=(224, 224))
    seed = index * 10_000_000

    def once():
        nonlocal seed
        clips = aug.scene_clips(scene, params, list(range(seed, seed + batch)))
        seed += batch
        return clips

    for _ in range(5):
        once()
    wp.synchronize_device(device)
    ready.put(index)
    start.wait()
    t_end = time.perf_counter() + duration
    walls, cpus, wait = [], [], []
    while time.perf_counter() < t_end:
        waits[0] = 0.0
        t, c = time.perf_counter(), time.thread_time()
        once()
        walls.append(time.perf_counter() - t)
        cpus.append(time.thread_time() - c)
        wait.append(waits[0])
    result.put((index, walls, cpus, wait))


def _burner(duration: float, index: int, ready, start, result) -> None:
    rng = np.random.default_rng(index)
    small = [rng.random((64, 3)) for _ in range(8)]
    src = np.ones(2_819_512, np.uint8)
    dst = np.empty_like(src)
    ready.put(index)
    start.wait()
    t_end = time.perf_counter() + duration
    n = 0
    while time.perf_counter() < t_end:
        for _ in range(50):  # ~the small NumPy calls of planning
            a = small[n % 8]
            small[n % 8] = np.minimum(np.maximum(a * 1.0001, 0.0), 1.0) + (a.sum(axis=1, keepdims=True) * 1e-9)
            n += 1
        np.copyto(dst, src)  # a body's copy
    result.put((index, [], [], []))


def scenario(device: str, batch: int, duration: float, kind: str, k: int) -> dict:
    ctx = mp.get_context("spawn")
    ready, result, start = ctx.Queue(), ctx.Queue(), ctx.Event()
    ps = [ctx.Process(target=_pipeline, args=(device, batch, duration, 0, ready, start, result, True))]
    for i in range(1, k + 1):
        if kind == "cpu":
            ps.append(ctx.Process(target=_burner, args=(duration + 1.0, i, ready, start, result)))
        else:
            ps.append(ctx.Process(target=_pipeline, args=(device, batch, duration + 1.0, i, ready, start, result,
                                                          False)))
    res = run_together(ps, ready, start, result, duration)
    _, walls, cpus, waits = next(r for r in res if r[0] == 0)
    w, c, s = (np.array(x) * 1e3 for x in (walls, cpus, waits))
    peers = [r for r in res if r[0] != 0 and r[1]]
    peer_calls = sum(len(r[1]) for r in peers)
    return {"background": "alone" if k == 0 else f"{kind}{k}", "batch": batch, "calls": len(w),
            "wall ms": float(np.median(w)), "wall p90": float(np.percentile(w, 90)),
            "cpu ms": float(np.median(c)), "wait ms": float(np.median(s)),
            "other ms": float(np.median(w - c)),
            "peer calls/s": peer_calls / (duration + 1.0) if peers else None}


class _Mps:
    """An MPS control daemon with private pipe and log directories, for the ``-mps`` rows."""

    def __enter__(self):
        self.root = tempfile.mkdtemp(prefix="mps-")
        self.env = {"CUDA_MPS_PIPE_DIRECTORY": os.path.join(self.root, "pipe"),
                    "CUDA_MPS_LOG_DIRECTORY": os.path.join(self.root, "log")}
        for d in self.env.values():
            os.makedirs(d)
        subprocess.run(["nvidia-cuda-mps-control", "-d"], env={**os.environ, **self.env}, check=True, timeout=60)
        os.environ.update(self.env)
        return self

    def __exit__(self, *exc):
        subprocess.run(["nvidia-cuda-mps-control"], input=b"quit\n", env={**os.environ, **self.env}, timeout=60)
        for k in self.env:
            os.environ.pop(k, None)
        shutil.rmtree(self.root, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--batch", type=int, default=2)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--burners", default="6,12", help="CPU-burner counts")
    ap.add_argument("--peers", default="4,6", help="GPU peer counts")
    ap.add_argument("--mps", action="store_true", help="also the GPU peer rows under an MPS daemon")
    ap.add_argument("--json", default=None)
    add_results_option(ap)
    args = ap.parse_args(argv)
    rows = [scenario(args.device, args.batch, args.duration, "cpu", 0)]
    print(rows[-1], flush=True)
    for k in (int(x) for x in args.burners.split(",") if x):
        rows.append(scenario(args.device, args.batch, args.duration, "cpu", k))
        print(rows[-1], flush=True)
    for k in (int(x) for x in args.peers.split(",") if x):
        rows.append(scenario(args.device, args.batch, args.duration, "gpu", k))
        print(rows[-1], flush=True)
    if args.mps and args.peers:
        with _Mps():
            for k in (0, *(int(x) for x in args.peers.split(",") if x)):
                row = scenario(args.device, args.batch, args.duration, "gpu", k)
                row["background"] += "-mps"
                rows.append(row)
                print(rows[-1], flush=True)
    cols = ["background", "batch", "calls", "wall ms", "wall p90", "cpu ms", "wait ms", "other ms", "peer calls/s"]
    print()
    print("device:", device_name(args.device), gpu_info())
    print(table(rows, cols))
    append_results(args.results, "A small batch on a shared host (`bench_contention.py`)", [table(rows, cols)],
                   f"One probe process, {args.duration:g} s a row; medians of its calls (wall, its own CPU, the "
                   "wall time in device reads and synchronisations, wall minus CPU).", label=args.results_label)
    save(args.json, {"device": device_name(args.device), "gpu": gpu_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
