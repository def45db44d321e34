"""Planning time of one batch, alone and with threads encoding clips beside it in the same process.

Why the service encodes on the worker thread (``server.encoding.encode_on_worker``): Warp launches
and many NumPy calls release the GIL, and the planning thread then waits for the encoding threads'
switch intervals to get it back.

    python benchmarks/bench_gil_convoy.py [--device cpu] [--batch 8] [--threads 1,3]
"""
import argparse
import sys
import threading
import time

import numpy as np
from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.pipeline import _Plan, _Spec
ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--device", default="cpu")
ap.add_argument("--batch", type=int, default=8)
ap.add_argument("--threads", default="1,3")
ap.add_argument("--switch-interval-ms", type=float, default=0.5, help="as the service sets it")
args = ap.parse_args()
sys.setswitchinterval(args.switch_interval_ms / 1000.0)
aug = Augmentor(args.device)
scene = aug.scene(sample_frames(1, 480, 640))
params = ClipParams(num_views=8, resolution=(224, 224))
clip = aug.scene_clips(scene, params, [1])[0]
def plan_times(n=40, b=args.batch):
    ts = []
    for k in range(n):
        specs = [_Spec(seed=k * 100 + s, groups=[(0, 8)], union=False) for s in range(b)]
        t0 = time.perf_counter(); _Plan.build(scene, params, specs); ts.append(time.perf_counter() - t0)
    return np.median(ts) * 1e3
stop = False
def encoder():
    while not stop:
        codec.encode_clip_buffer(clip)
print(f"device {aug.device}, batch {args.batch}, 8 views of 224x224 from 640x480, medians of 40 plans")
print("alone: plan %.2f ms" % plan_times())
for k in [int(t) for t in args.threads.split(",")]:
    stop = False
    th = [threading.Thread(target=encoder) for _ in range(k)]
    [t.start() for t in th]
    print("with %d encoding threads: plan %.2f ms" % (k, plan_times()))
    stop = True
    [t.join() for t in th]
print("alone again: plan %.2f ms" % plan_times())
