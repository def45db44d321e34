"""Pipeline throughput: Image-to-Clips and Clips-to-Clips, frames resident on the device.

Image-to-Clips: one 640x480 sample frame prepared once (``Augmentor.scene``), clips of 8 views of
224x224 by ``image_to_clips`` in batches of B distinct seeds. Clips-to-Clips: 5 posed 640x480
frames, clips of 8 (and 5) views by ``clips_to_clips_many``. Each batch is timed end to end (host
planning, launches, device-to-host copies, Clip objects); the planning alone is timed too, so the
host share is visible. Medians over repeated batches, after a warm-up that compiles the kernels.

    python benchmarks/bench_pipeline.py [--devices cpu,cuda:0] [--batches 1,16,64,256] [--json out.json]
"""

from __future__ import annotations

import argparse
import sys

import warp as wp

from common import device_name, gpu_info, save, table, timeit

from puzzles_warp import Augmentor, ClipParams
from puzzles_warp import pipeline as pl
from puzzles_warp.samples import sample_frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", default=None)
    ap.add_argument("--batches", default="1,16,64,256", help="Image-to-Clips batch sizes (GPU)")
    ap.add_argument("--cpu-batches", default="1,8", help="batch sizes on the CPU")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    wp.init()
    devices = args.devices.split(",") if args.devices else ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    frames = sample_frames(5, 480, 640, kind="orbit")
    p8 = ClipParams(num_views=8, resolution=(224, 224))
    p5 = ClipParams(num_views=5, resolution=(224, 224))
    rows = []
    seed_base = [0]

    def seeds(n):
        seed_base[0] += n
        return list(range(seed_base[0], seed_base[0] + n))

    for dev in devices:
        aug = Augmentor(dev)
        s1 = aug.scene(frames[0])
        s5 = aug.scene(frames)
        aug.image_to_clips(s1, p8, seeds(2))
        aug.clips_to_clips_many(s5, p8, seeds(2))
        batches = [int(b) for b in (args.cpu_batches if dev == "cpu" else args.batches).split(",")]
        rep = max(2, args.repeat // 2) if dev == "cpu" else args.repeat
        for B in batches:
            r = timeit(lambda: aug.image_to_clips(s1, p8, seeds(B)), dev, repeat=rep, warmup=1)
            specs = [pl._Spec(seed=s, groups=[(0, 8)], union=False) for s in range(B)]
            rp = timeit(lambda: pl._Plan.build(s1, p8, specs), dev, repeat=rep, warmup=1)
            rows.append({"device": dev, "pipeline": "image_to_clips 1 frame -> 8 x 224x224", "batch": B,
                         "clips/s": B / r["median_ms"] * 1e3, "ms/clip": r["median_ms"] / B,
                         "plan ms/clip": rp["median_ms"] / B})
            print(rows[-1], flush=True)
        for views, p in ((8, p8), (5, p5)):
            for B in batches[:3]:
                r = timeit(lambda: aug.clips_to_clips_many(s5, p, seeds(B)), dev, repeat=rep, warmup=1)
                rows.append({"device": dev, "pipeline": f"clips_to_clips 5 frames -> {views} x 224x224", "batch": B,
                             "clips/s": B / r["median_ms"] * 1e3, "ms/clip": r["median_ms"] / B})
                print(rows[-1], flush=True)
    print()
    print("devices:", ", ".join(f"{d} = {device_name(d)}" for d in devices), gpu_info())
    print(table(rows, ["device", "pipeline", "batch", "clips/s", "ms/clip", "plan ms/clip"]))
    save(args.json, {"devices": {d: device_name(d) for d in devices}, "gpu": gpu_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
