"""Host-side profile of ``image_to_clips`` at small batches (cProfile): where the fixed per-call
cost goes (planning NumPy calls, Warp launches and array creation, copies, syncs).

    python benchmarks/profile_host.py [--device cuda:0] [--batches 1,4] [--calls 50] [--top 30]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time

import warp as wp

from puzzles_warp import Augmentor, ClipParams
from puzzles_warp.samples import sample_frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0" if wp.is_cuda_available() else "cpu")
    ap.add_argument("--batches", default="1,4")
    ap.add_argument("--calls", type=int, default=50)
    ap.add_argument("--top", type=int, default=30)
    ap.add_argument("--sort", default="tottime", choices=("tottime", "cumtime"))
    args = ap.parse_args(argv)
    wp.config.log_level = wp.LOG_WARNING
    aug = Augmentor(args.device)
    scene = aug.scene(sample_frames(1, 480, 640)[0])
    params = ClipParams(num_views=8, resolution=(224, 224))
    seed = [0]

    def call(b):
        clips = aug.image_to_clips(scene, params, list(range(seed[0], seed[0] + b)))
        seed[0] += b
        return clips

    for b in (int(x) for x in args.batches.split(",")):
        for _ in range(5):
            call(b)
        t = time.perf_counter()
        for _ in range(args.calls):
            call(b)
        wall = (time.perf_counter() - t) / args.calls * 1e3
        pr = cProfile.Profile()
        pr.enable()
        for _ in range(args.calls):
            call(b)
        pr.disable()
        s = io.StringIO()
        pstats.Stats(pr, stream=s).sort_stats(args.sort).print_stats(args.top)
        print(f"=== batch {b}: {wall:.2f} ms a call unprofiled ({wall / b:.2f} ms a clip), {args.calls} calls profiled")
        print("\n".join(line[:160] for line in s.getvalue().splitlines()[4:]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
