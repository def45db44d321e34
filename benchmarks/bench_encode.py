"""Encoding one clip body, by where it is built: why the pipeline workers use a body arena.

Each line is the median of ``--repeat`` encodes of the same clips (8 views of 224x224 from a
640x480 frame by default, a 2.82 MB float32 body):

* ``new memory``: a fresh buffer each time (``np.empty``), as a serving process encodes;
* ``new exchange file``: a memory map of a new file of ``--dir`` (``/dev/shm`` by default), pages
  reserved first, as the pipeline workers did before the arena;
* ``arena span``: a span of a :class:`~puzzles_warp.server.arena.BodyArena`, with ``--held``
  other spans held meanwhile (bodies not yet copied out);
* ``plain copy``: copying the body's bytes once, the floor.

    python benchmarks/bench_encode.py [--views 8] [--resolution 224 224] [--repeat 50]
"""
import argparse
import os
import tempfile
import time

import numpy as np

from puzzles_warp import Augmentor, ClipParams, codec
from puzzles_warp.samples import sample_frames
from puzzles_warp.server.arena import BodyArena
from puzzles_warp.server.pool import MappedFile, unlink_quietly

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--views", type=int, default=8)
ap.add_argument("--resolution", type=int, nargs=2, default=(224, 224))
ap.add_argument("--repeat", type=int, default=50)
ap.add_argument("--held", type=int, default=40)
ap.add_argument("--dir", default="/dev/shm" if os.access("/dev/shm", os.W_OK) else None)
args = ap.parse_args()

aug = Augmentor("cpu")
clips = aug.scene_clips(aug.scene(sample_frames(1, 480, 640)),
                        ClipParams(num_views=args.views, resolution=tuple(args.resolution)), list(range(8)))
nbytes = len(codec.encode_clip(clips[0]))


def median_ms(fn) -> float:
    fn(0)  # first touch of anything lazily made
    times = []
    for i in range(args.repeat):
        t0 = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def new_memory(i):
    codec.encode_clip_buffer(clips[i % len(clips)])


folder = tempfile.mkdtemp(prefix="bench-encode-", dir=args.dir)


def new_file(i):
    path = os.path.join(folder, f"{i}.body")
    target = MappedFile(path)
    codec.encode_clip_buffer(clips[i % len(clips)], alloc=target).release()
    target.close()
    unlink_quietly(path)


arena = BodyArena((args.held + 2) * nbytes)
held = [arena.alloc(nbytes) for _ in range(args.held)]


def arena_span(i):
    span = arena.alloc(nbytes)
    view = arena.view(span[0], nbytes)
    codec.encode_clip_buffer(clips[i % len(clips)], alloc=lambda n: view[:n])
    view.release()
    held.append(span)
    arena.free(*held.pop(0))


body = np.frombuffer(codec.encode_clip(clips[0]), np.uint8)
target = np.empty_like(body)
print(f"{args.views} views of {args.resolution[0]}x{args.resolution[1]}: {nbytes / 1e6:.2f} MB a body; "
      f"medians of {args.repeat} (ms)")
print(f"new memory: {median_ms(new_memory):.3f}")
print(f"new exchange file ({args.dir or tempfile.gettempdir()}): {median_ms(new_file):.3f}")
print(f"arena span ({args.held} held): {median_ms(arena_span):.3f}")
print(f"plain copy: {median_ms(lambda i: np.copyto(target, body)):.3f}")
os.rmdir(folder)
