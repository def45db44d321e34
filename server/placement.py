"""Clip bodies laid out in the body arena before their images leave the device.

Without it a clip's images cross host memory twice in the pipeline worker: from the device into
the batch's page-locked staging block, and from there into the body's arena span (2.8 MB a clip of
8 views of 224x224, ~0.6 ms of the worker thread's time; the metadata is the rest of the encode).
With the arena page-locked (:meth:`~.arena.BodyArena.register_cuda`), each clip gets its span
before the batch's images are copied: the span is the clip body as :mod:`puzzles_warp.codec` lays
it out, with room for the header in front, and the device copies the images straight to their
places in it (:meth:`puzzles_warp.batch.ClipBatch.clips`, ``into``). Encoding then writes only
the header (padded with spaces up to the images: the safetensors format allows it) and the small
tensors.

Header room is learnt per view count from the headers written (their longest, plus a margin); a
header that does not fit (a clip with longer metadata than any before) is encoded into a new span
as before, by a copy, and the room grows.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from puzzles_warp import codec

from .arena import BodyArena
from .encoding import ClipEncoding

_ROOM_FIXED = 1024
_ROOM_PER_VIEW = 1280
"""First guess of a header's room before one of its view count was written: 8 views' headers are
7.9-9.0 KB (the built-in scene, 20 seeds), 1 view's 2.0-2.1 KB."""
_ROOM_MARGIN = 512
MAX_ROOM = 1 << 20
"""Header room beyond which a clip is encoded by a copy instead."""


@dataclass
class Reservation:
    """A clip body's span, its images placed in it, waiting for its header."""

    offset: int
    length: int
    data_at: int
    """Where the data starts in the span (the header's room ends)."""
    num_views: int


class BodyPlacement:
    """Reservations of arena spans for the clips of the batch being made (the worker thread
    reserves, encodes and releases; the arena's own lock makes it safe beside the loop's frees).

    Args:
        arena: the worker's body arena (page-locked for a CUDA device, or any arena for the CPU
            device, whose copies are plain ones either way).
        counter: a Prometheus counter labelled by outcome (``placed``, ``missed``), counted with
            :attr:`placed` and :attr:`missed` (``Metrics.bodies_placed``), if any.
    """

    def __init__(self, arena: BodyArena, counter: Any = None):
        self.arena = arena
        self._counter = counter
        self._held: dict[int, tuple[Any, Reservation]] = {}
        self._room: dict[int, int] = {}
        self._lock = threading.Lock()
        self.placed = 0
        """Bodies whose images were placed and that were encoded in place."""
        self.missed = 0
        """Bodies placed whose header did not fit its room (encoded by a copy instead)."""

    def room(self, num_views: int) -> int:
        """Bytes reserved for the header (its 8-byte length included) of a clip of ``num_views``."""
        r = self._room.get(num_views)
        return r if r is not None else _align(8 + _ROOM_FIXED + _ROOM_PER_VIEW * num_views)

    def learn(self, num_views: int, header_bytes: int) -> None:
        """A header of ``num_views`` views took ``header_bytes`` (its JSON): the room covers it."""
        want = _align(8 + header_bytes + header_bytes // 16 + _ROOM_MARGIN)
        have = self._room.get(num_views)
        if have is None or want > have:
            self._room[num_views] = min(want, MAX_ROOM)

    def finished(self, res: Reservation, header_bytes: int, placed: bool) -> None:
        """A reservation's body was encoded in place (``placed``), or missed its room: count it and
        learn its header's ``header_bytes`` (its JSON) for the next clips of its view count."""
        self.learn(res.num_views, header_bytes)
        if placed:
            self.placed += 1
        else:
            self.missed += 1
        if self._counter is not None:
            self._counter.labels("placed" if placed else "missed").inc()

    def reserve(self, job: Any, shape: tuple[int, int, int]) -> dict[str, np.ndarray] | None:
        """The arrays to place ``job``'s clip's images in (views of a new span), or None: the job
        is not a plain safetensors body, or the arena has no room (it then takes the copy path)."""
        enc: ClipEncoding = job.encoding or ClipEncoding()
        if enc.kind != "clip":
            return None
        M, H, W = shape
        layout, data_bytes = codec.clip_data_layout(M, H, W, depth_dtype=enc.depth_dtype,
                                                    include_valid=enc.include_valid, include_pts3d=enc.include_pts3d)
        # A job placed again (a batch that failed, rerun one by one) gives its first span back first.
        self.release(job)
        room = self.room(M)
        span = self.arena.alloc(room + data_bytes)
        if span is None:
            return None
        res = Reservation(span[0], span[1], room, M)
        with self._lock:
            self._held[id(job)] = (job, res)
        base = span[0] + room
        out = {}
        for name in ("rgb", "depth", "valid"):
            if name not in layout:
                continue
            off, shp, dt = layout[name]
            if name == "depth" and dt != np.float32:  # (float16: converted by the encode's copy)
                continue
            out[name] = np.frombuffer(self.arena.map, dt, int(np.prod(shp)), base + off).reshape(shp)
        return out

    def take(self, job: Any) -> Reservation | None:
        """``job``'s reservation, now the caller's to encode into or free."""
        with self._lock:
            held = self._held.pop(id(job), None)
        return held[1] if held is not None else None

    def release(self, job: Any) -> None:
        """Free ``job``'s reservation if nobody took it (a failed or cancelled job)."""
        res = self.take(job)
        if res is not None:
            self.arena.free(res.offset, res.length)

    @property
    def held(self) -> int:
        """Reservations not taken or released yet."""
        with self._lock:
            return len(self._held)


def _align(n: int) -> int:
    return -(-int(n) // 8) * 8
