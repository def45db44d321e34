"""Scaling of Image-to-Clips throughput with views per clip, output size, input size and batch.

Each sweep varies one factor around the reference point (8 views of 224x224 from a 640x480 frame,
batch 64 on a GPU / 4 on the CPU) and reports clips/s (median over repeated batches, planning,
launches and copies included) and the host planning share.

    python benchmarks/bench_scaling.py --device cuda:0 [--json out.json]
"""

from __future__ import annotations

import argparse
import sys

import warp as wp

from common import add_results_option, append_results, device_name, gpu_info, save, table, timeit

from puzzles_warp import Augmentor, ClipParams
from puzzles_warp import pipeline as pl
from puzzles_warp.samples import sample_frames


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--json", default=None)
    add_results_option(ap)
    args = ap.parse_args(argv)
    wp.init()
    dev = args.device or ("cuda:0" if wp.is_cuda_available() else "cpu")
    aug = Augmentor(dev)
    ref_batch = 64 if dev != "cpu" else 4
    scenes = {}

    def scene(h, w):
        if (h, w) not in scenes:
            scenes[(h, w)] = aug.scene(sample_frames(1, h, w)[0])
        return scenes[(h, w)]

    counter = [0]

    def measure(factor, value, h=480, w=640, views=8, res=224, batch=ref_batch):
        sc = scene(h, w)
        p = ClipParams(num_views=views, resolution=(res, res))

        def run():
            counter[0] += batch
            return aug.image_to_clips(sc, p, list(range(counter[0], counter[0] + batch)))

        r = timeit(run, dev, repeat=args.repeat, warmup=1)
        specs = [pl._Spec(seed=s, groups=[(0, views)], union=False) for s in range(batch)]
        rp = timeit(lambda: pl._Plan.build(sc, p, specs), dev, repeat=args.repeat, warmup=1)
        row = {"factor": factor, "value": value, "clips/s": batch / r["median_ms"] * 1e3,
               "views/s": batch * views / r["median_ms"] * 1e3, "plan share": rp["median_ms"] / r["median_ms"]}
        print(row, flush=True)
        return row

    rows = []
    for v in (2, 4, 8, 16, 32):
        rows.append(measure("views per clip", v, views=v))
    for s in (128, 224, 320, 512):
        rows.append(measure("output size", f"{s}x{s}", res=s))
    for h, w in ((240, 320), (480, 640), (960, 1280)):
        rows.append(measure("input size", f"{w}x{h}", h=h, w=w))
    for b in ((1, 16, 64, 256) if dev != "cpu" else (1, 2, 4, 8)):
        rows.append(measure("batch", b, batch=b))
    print()
    print("device:", dev, "=", device_name(dev), gpu_info())
    print(table(rows, ["factor", "value", "clips/s", "views/s", "plan share"]))
    append_results(args.results, "Scaling (`bench_scaling.py`)", [table(rows, ["factor", "value", "clips/s", "views/s", "plan share"])],
                   f"Image-to-Clips on {dev}; one factor varied at a time from 8 views of 224x224, 640x480 input, batch "
                   f"{ref_batch}; medians over {args.repeat} calls after a warm-up.",
                   label=args.results_label)
    save(args.json, {"device": device_name(dev), "gpu": gpu_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
