"""Warp build options of one kernel module against its kernels' device time (CUDA only).

Each configuration must run in its own process (module options are fixed once a module is
loaded): ``--max-unroll`` (Warp's limit on unrolled fixed-size loops, 16 by default),
``--grid-stride on|off`` and, for the surface pass, ``--block-dim``. Unset options keep the
module's own. Prints the device ms per clip of the module's kernels (``--kernel``: a substring of
their names) in a batch of Image-to-Clips clips (8 views of 224x224 from 640x480).

    python benchmarks/bench_build_options.py --module surface --max-unroll 16 --grid-stride on  # Warp defaults
    python benchmarks/bench_build_options.py --module agreement --kernel _agreement_kernel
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
    ap.add_argument("--module", default="surface", help="module of puzzles_warp.kernels")
    ap.add_argument("--kernel", default="_resolve_kernel", help="substring of the timed kernels' names")
    ap.add_argument("--block-dim", type=int, default=None)
    ap.add_argument("--max-unroll", type=int, default=None)
    ap.add_argument("--grid-stride", choices=("on", "off"), default=None)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    wp.config.quiet = True
    from puzzles_warp import Augmentor, ClipParams
    import importlib

    from puzzles_warp.kernels import surface

    module = importlib.import_module(f"puzzles_warp.kernels.{args.module}")
    from puzzles_warp.samples import sample_frames

    opts = {}
    if args.max_unroll is not None:
        opts["max_unroll"] = args.max_unroll
    if args.grid_stride is not None:
        opts["default_grid_stride"] = args.grid_stride == "on"
    if opts:
        wp.set_module_options(opts, module=module)
    if args.block_dim is not None:
        surface.RESOLVE_BLOCK_DIM = args.block_dim
    opts = wp.get_module_options(module)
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
        per_clip.append(sum(x.elapsed for x in res if args.kernel in x.name) / args.batch)
    row = {"module": args.module, "block_dim": surface.RESOLVE_BLOCK_DIM if args.module == "surface" else None, "max_unroll": opts.get("max_unroll"),
           "grid_stride": opts.get("default_grid_stride"), "batch": args.batch,
           "device ms/clip": round(statistics.median(per_clip), 5), "min": round(min(per_clip), 5)}
    print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
