"""How a clip becomes a response body: the safetensors clip or its PNG contact sheet.

Shared by the routes (a serving process that makes its own clips encodes them in its thread pool)
and by the pipeline worker processes of ``--pipeline-workers`` (which encode the clips they make, so
that the HTTP processes only move bytes).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Literal, Sequence

from puzzles_warp import codec
from puzzles_warp.contact_sheet import contact_sheet, encode_png
from puzzles_warp.types import Clip, Frame

PNG = "image/png"
MAX_SHEET_SOURCES = 8
"""Contact sheets draw the source frames only for scenes of at most this many frames."""


@dataclass(frozen=True)
class ClipEncoding:
    """What the client asked the body to be (from the clip request and its Accept header)."""

    kind: Literal["clip", "png"] = "clip"
    """``clip``: safetensors (``codec.CLIP_MEDIA_TYPE``); ``png``: the contact sheet."""
    depth_dtype: Literal["float32", "float16"] = "float32"
    include_valid: bool = False
    include_pts3d: bool = False

    @property
    def media_type(self) -> str:
        return PNG if self.kind == "png" else codec.CLIP_MEDIA_TYPE

    def to_wire(self) -> list:
        return [self.kind, self.depth_dtype, self.include_valid, self.include_pts3d]

    @classmethod
    def from_wire(cls, value: Sequence) -> "ClipEncoding":
        kind, depth_dtype, include_valid, include_pts3d = value
        return cls(kind, depth_dtype, bool(include_valid), bool(include_pts3d))


def encode_body(clip: Clip, sources: Sequence[Frame], enc: ClipEncoding,
                alloc: Callable[[int], memoryview] | None = None,
                copy: Callable[[list], None] | None = None, data_at: int | None = None) -> bytes | memoryview | None:
    """The response body (blocking: run it off the event loop). ``alloc`` gives the buffer a
    safetensors body is built in, ``copy`` takes over the copies of its images, ``data_at`` fixes
    where its data starts (None returned when the header does not fit before it; see
    :func:`puzzles_warp.codec.write_safetensors`).

    Raises:
        InputError: float16 depth asked for a clip whose depth does not fit it.
    """
    if enc.kind == "png":
        return encode_png(contact_sheet(clip, list(sources) if len(sources) <= MAX_SHEET_SOURCES else None))
    return codec.encode_clip_buffer(clip, depth_dtype=enc.depth_dtype, include_valid=enc.include_valid,
                                    include_pts3d=enc.include_pts3d, alloc=alloc, copy=copy, data_at=data_at)


def encode_on_worker(encode_metric=None, write: Callable | None = None) -> Callable:
    """A ``finish_clip`` for :class:`~puzzles_warp.server.executor.ThreadExecutor`: the worker thread
    encodes each safetensors body right after its batch, and the clip itself is dropped.

    Encoding on the thread that plans the batches, not in a pool of threads beside it, is faster in
    total: every Warp launch and many NumPy calls release the GIL, and a thread that releases it waits
    for another thread's switch interval to get it back. Planning a batch of 8 on the dev box took
    5.9 ms alone, 21 ms with one thread encoding clips beside it and 85 ms with three, against
    ~0.7 ms a clip to encode. Contact sheets (slow PNG compression) are left to the caller's thread pool.

    Args:
        encode_metric: the histogram that records encoding times (``Metrics.encode``), if any.
        write: ``write(job, result, encoding)`` puts the body where it goes (a pipeline worker: a file
            of the exchange directory, ``result.body_path``); default: in memory, ``result.body``.
    """

    def in_memory(job, result, enc: ClipEncoding) -> None:
        result.body = encode_body(result.clip, result.sources, enc)

    put = write or in_memory

    def finish(job, result):
        enc = job.encoding or ClipEncoding()
        if enc.kind != "clip":
            return result
        result.clip.meta["scene_id"] = job.scene_id
        t0 = time.perf_counter()
        put(job, result, enc)
        result.encode_s = time.perf_counter() - t0
        if encode_metric is not None:
            encode_metric.observe(result.encode_s)
        result.clip = None
        return result

    return finish
