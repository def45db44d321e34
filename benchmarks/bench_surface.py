"""Build options of the surface pass (the largest device cost) against its device time.

Each configuration must run in its own process (module options are fixed once a module is
loaded): ``--block-dim`` threads per block, ``--max-unroll`` (Warp's limit on unrolled fixed-size
loops; 16 by default) and ``--lean`` (no grid-stride loop). Prints the device ms per clip of the
surface kernel in a batch of Image-to-Clips clips (8 views of 224x224 from 640x480), CUDA only.

    for b in 64 128 256; do python benchmarks/bench_surface.py --block-dim $b; done
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys

import warp as wp


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--block-dim", type=int, default=256)
    ap.add_argument("--max-unroll", type=int, default=None)
    ap.add_argument("--lean", action="store_true")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    from puzzles_warp import Augmentor, ClipParams
    from puzzles_warp.kernels import surface
    from puzzles_warp.samples import sample_frames

    opts = {}
    if args.max_unroll is not None:
        opts["max_unroll"] = args.max_unroll
    if args.lean:
        opts["default_grid_stride"] = False
    if opts:
        wp.set_module_options(opts, module=surface)
    surface.RESOLVE_BLOCK_DIM = args.block_dim
    aug = Augmentor(args.device)
    scene = aug.scene(sample_frames(1, 480, 640, kind="orbit")[0])
    params = ClipParams(num_views=8, resolution=(224, 224))
    aug.image_to_clips(scene, params, list(range(args.batch)))
    per_clip = []
    for r in range(args.repeat):
        seeds = list(range((r + 1) * args.batch, (r + 2) * args.batch))
        wp.synchronize_device(args.device)
        wp.timing_begin(cuda_filter=wp.TIMING_KERNEL)
        aug.image_to_clips(scene, params, seeds)
        res = wp.timing_end()
        per_clip.append(sum(x.elapsed for x in res if "_resolve_kernel" in x.name) / args.batch)
    row = {"block_dim": args.block_dim, "max_unroll": args.max_unroll, "lean": args.lean, "batch": args.batch,
           "surface ms/clip": round(statistics.median(per_clip), 5), "min": round(min(per_clip), 5)}
    print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
