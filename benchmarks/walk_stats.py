"""The surface pass's work per pixel, counted by its NumPy twin on the views of real batches:
surface walks, cells tested, and the walks that fall back to the four cells around a corner
(how many of those find a hit). The Warp kernel tests the same cells, so these counts say where
its time goes on any device, without a timer (the dev box's timings vary by +-15 %).

    python benchmarks/walk_stats.py [--resolution 96 96] [--batch 2] [--results [FILE]]

The twin loops over pixels in Python (~50 us a pixel): keep the views small.
"""
import argparse
import collections

import warp as wp
from common import add_results_option, append_results

from puzzles_warp import Augmentor, ClipParams, kernels
from puzzles_warp import pipeline as pl
from puzzles_warp.kernels import reference as ref
from puzzles_warp.samples import sample_frames

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--resolution", type=int, nargs=2, default=(96, 96))
ap.add_argument("--views", type=int, default=8)
ap.add_argument("--batch", type=int, default=2)
ap.add_argument("--frame-size", type=int, nargs=2, default=(480, 640))
add_results_option(ap)
args = ap.parse_args()
wp.config.log_level = wp.LOG_WARNING

aug = Augmentor("cpu")
params = ClipParams(num_views=args.views, resolution=tuple(args.resolution))
H, W = args.frame_size
cases = {
    "Image-to-Clips": (aug.scene(sample_frames(1, H, W)[0]), aug.image_to_clips),
    "Clips-to-Clips": (aug.scene(sample_frames(3, H, W, kind="orbit")), aug.clips_to_clips_many),
}
resolve = kernels.resolve_surface
setting = f"{args.batch} clips of {args.views} views of {args.resolution[0]}x{args.resolution[1]} from {H}x{W}, built-in sample scene"
lines = ["| case | rendered pixels | walks / px | cells / px | corner cells (share of cells) | fallback walks with a hit | cells not retested |",
         "|---|---|---|---|---|---|---|"]
print(setting)
print(*lines, sep="\n")
for name, (scene, make) in cases.items():
    captured = []

    def capture(*a, **k):
        captured.append(a)
        return resolve(*a, **k)

    pl.kernels.resolve_surface = capture
    try:
        make(scene, params, list(range(args.batch)))
    finally:
        pl.kernels.resolve_surface = resolve
    total: collections.Counter = collections.Counter()
    for a in captured:
        stats: dict = {}
        ref.resolve_surface(*[x.numpy() if isinstance(x, wp.array) else x for x in a], stats=stats)
        total.update(stats)
    px, cells = max(total["pixels"], 1), max(total["cells"], 1)
    hit = total["fallback_hits"] / max(total["fallbacks"], 1)
    lines.append(f"| {name} | {total['pixels']} | {total['walks'] / px:.2f} | {cells / px:.2f} | "
                 f"{total['corner_cells'] / cells:.1%} | {hit:.1%} of {total['fallbacks']} | "
                 f"{total['skipped_cells'] / (cells + total['skipped_cells']):.1%} |")
    print(lines[-1])
append_results(args.results, "Surface pass work per pixel (walk_stats.py)", ["\n".join(lines)], note=setting + ".",
               label=args.results_label)
