"""Several processes feeding one device: aggregate Image-to-Clips throughput.

One process plans on one host core (NumPy, under its GIL) while the device idles between its
launches; the service runs one pipeline per HTTP process (``--http-workers``), each with its own
CUDA context on the same GPU. This measures that arrangement without HTTP: P processes, each with
its own Augmentor and resident scene on the device, each making batches of B clips for a fixed
time after a common start; clips/s is the sum. ``--out device`` keeps the images on the device
(``render_batch``), ``--out host`` returns host clips (``scene_clips``); ``--frames 5`` makes
Clips-to-Clips clips of a 5-frame scene instead.

    python benchmarks/bench_multiproc.py --device cuda:0 --procs 1,2,4,8 --batch 32 --duration 6
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import time

from children import run_together
from common import (add_results_option, add_surface_option, append_results, apply_surface_option, device_name, gpu_info,
                    save, table)


def _child(device: str, out: str, frames: int, batch: int, duration: float, index: int, ready, start, result,
           single_pass: bool = False) -> None:
    import warp as wp

    wp.config.quiet = True
    from puzzles_warp import Augmentor, ClipParams

    apply_surface_option(single_pass)
    from puzzles_warp.samples import sample_frames

    aug = Augmentor(device)
    scene = aug.scene(sample_frames(frames, 480, 640, kind="orbit"))
    params = ClipParams(num_views=8, resolution=(224, 224))
    seed = index * 10_000_000

    def once():
        nonlocal seed
        seeds = list(range(seed, seed + batch))
        seed += batch
        if out == "device":
            aug.render_batch(scene, params, seeds)
        else:
            aug.scene_clips(scene, params, seeds)

    for _ in range(3):
        once()
    wp.synchronize_device(device)
    ready.put(index)
    start.wait()
    t0 = time.perf_counter()
    c0 = time.process_time()
    n = 0
    while time.perf_counter() - t0 < duration:
        once()
        n += batch
    wp.synchronize_device(device)
    result.put((index, n, time.perf_counter() - t0, time.process_time() - c0))


def run(device: str, out: str, frames: int, procs: int, batch: int, duration: float, single_pass: bool = False) -> dict:
    ctx = mp.get_context("spawn")
    ready, result, start = ctx.Queue(), ctx.Queue(), ctx.Event()
    ps = [ctx.Process(target=_child, args=(device, out, frames, batch, duration, i, ready, start, result, single_pass))
          for i in range(procs)]
    res = run_together(ps, ready, start, result, duration)
    clips = sum(r[1] for r in res)
    wall = max(r[2] for r in res)
    cpu = sum(r[3] for r in res)
    mode = "image_to_clips" if frames == 1 else f"clips_to_clips {frames} frames"
    return {"mode": mode, "out": out, "surface": "1 pass" if single_pass else "default", "procs": procs, "batch": batch,
            "clips/s": clips / wall, "clips": clips, "s": wall,
            # CPU time of all processes per clip: what spinning on the GPU or planning costs the host.
            "cpu ms/clip": cpu / max(clips, 1) * 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--procs", default="1,2,4,8")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--duration", type=float, default=6.0)
    ap.add_argument("--out", default="device,host", help="device, host or both")
    ap.add_argument("--frames", type=int, default=1, help="frames of the scene: 1 = Image-to-Clips, more = Clips-to-Clips")
    add_surface_option(ap)
    ap.add_argument("--json", default=None)
    add_results_option(ap)
    args = ap.parse_args(argv)
    rows = []
    for out in args.out.split(","):
        for p in (int(x) for x in args.procs.split(",")):
            rows.append(run(args.device, out, args.frames, p, args.batch, args.duration, args.single_pass_surface))
            print(rows[-1], flush=True)
    import warp as wp

    wp.config.quiet = True
    print()
    print("device:", device_name(args.device), gpu_info())
    cols = ["mode", "out", "surface", "procs", "batch", "clips/s", "cpu ms/clip", "clips", "s"]
    print(table(rows, cols))
    append_results(args.results, "Several processes on one device (`bench_multiproc.py`)", [table(rows, cols)],
                   f"Each row one run of {args.duration:g} s after a common start (clips/s summed over the processes).",
                   label=args.results_label)
    save(args.json, {"device": device_name(args.device), "gpu": gpu_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
