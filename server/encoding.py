"""How a clip becomes a response body: the safetensors clip or its PNG contact sheet.

Shared by the routes (a serving process that makes its own clips encodes them in its thread pool)
and by the pipeline worker processes of ``--pipeline-workers`` (which encode the clips they make, so
that the HTTP processes only move bytes).
"""

from __future__ import annotations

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
                alloc: Callable[[int], memoryview] | None = None) -> bytes | memoryview:
    """The response body (blocking: run it off the event loop). ``alloc`` gives the buffer a
    safetensors body is built in (see :func:`puzzles_warp.codec.write_safetensors`).

    Raises:
        InputError: float16 depth asked for a clip whose depth does not fit it.
    """
    if enc.kind == "png":
        return encode_png(contact_sheet(clip, list(sources) if len(sources) <= MAX_SHEET_SOURCES else None))
    return codec.encode_clip_buffer(clip, depth_dtype=enc.depth_dtype, include_valid=enc.include_valid,
                                    include_pts3d=enc.include_pts3d, alloc=alloc)
