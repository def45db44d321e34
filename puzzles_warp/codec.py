"""Wire format shared by client and server: safetensors bodies with JSON metadata in the header.

Clip body (``application/vnd.puzzles-warp.clip+safetensors``): tensors stacked over the M views

* ``rgb`` ``[M, H, W, 3]`` uint8;
* ``depth`` ``[M, H, W]`` float32, or float16 on request (about 1e-3 relative precision: enough
  for training losses, not for the 1e-4 consistency checks);
* ``K`` ``[M, 3, 3]`` and ``camera_pose`` ``[M, 4, 4]`` float32 (camera-to-world);
* ``valid`` ``[M, H, W]`` bool only on request: by default it is implied by ``depth > 0`` (the
  views guarantee ``valid == depth > 0``), which saves an eighth of the body;
* ``pts3d`` ``[M, H, W, 3]`` float32 only on request (the client derives it from depth, K, pose);

and header metadata ``format``, ``version``, ``clip`` (JSON of the clip's meta), ``views`` (JSON list
of the views' meta; a non-finite number in them is written as ``null``). The header JSON may be followed by spaces (safetensors allows trailing
whitespace in the header): to 8-byte alignment, or up to images a writer placed at their offsets
first (:func:`clip_data_layout`, ``data_at``).

Frames body (``application/vnd.puzzles-warp.frames+safetensors``, scene upload): ``rgb``
``[N, H, W, 3]`` uint8, ``depth`` ``[N, H, W]`` (float32/float16 in depth units, or uint16 raw with
metadata ``depth_scale``: value / scale = depth), ``K`` ``[N, 3, 3]`` (or ``[3, 3]`` shared),
optional ``camera_pose`` ``[N, 4, 4]`` (required when N > 1). Never pickle.
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from typing import Any, Callable, Sequence

import numpy as np
import safetensors.numpy as stn
from safetensors import SafetensorError

from . import _json
from .errors import InputError
from .params import MAX_VIEW_PIXELS
from .types import Clip, Frame, View, check_frames

CLIP_MEDIA_TYPE = "application/vnd.puzzles-warp.clip+safetensors"
FRAMES_MEDIA_TYPE = "application/vnd.puzzles-warp.frames+safetensors"
WIRE_VERSION = "1"
DEPTH_DTYPES = {"float32": np.float32, "float16": np.float16}


_NUMPY_ST_DTYPES = frozenset({"BOOL", "U8", "I8", "U16", "I16", "F16", "U32", "I32", "F32", "U64", "I64", "F64"})
"""Safetensors dtypes that NumPy can load (no bfloat16 or float8)."""
_ST_DTYPES = {np.dtype(np.uint8): "U8", np.dtype(np.float16): "F16", np.dtype(np.float32): "F32",
              np.dtype(np.bool_): "BOOL", np.dtype(np.int32): "I32", np.dtype(np.uint16): "U16", np.dtype(np.float64): "F64"}


DEFER_COPY_BYTES = 64 << 10
"""Smallest tensor whose copy :func:`write_safetensors` hands to its ``copy`` (the images; not K or
poses)."""


def write_safetensors(tensors: dict[str, Any], metadata: dict[str, str],
                      alloc: Callable[[int], memoryview] | None = None,
                      copy: Callable[[list[tuple[np.ndarray, np.ndarray]]], None] | None = None,
                      data_at: int | None = None) -> memoryview | None:
    """safetensors bytes built with one copy of each tensor, straight from the (possibly strided)
    source arrays into one preallocated buffer; keys and metadata in the given order, so equal
    inputs give equal bytes (the safetensors library writes its metadata in hash order).

    Args:
        tensors: name -> array, or name -> ``(array, dtype)`` to convert during the copy.
        metadata: string metadata of the header.
        alloc: ``alloc(nbytes)`` returns the writable buffer to build the body in (a memory map
            of the file it is sent from, say); default: fresh uninitialised memory.
        copy: given, the tensors of :data:`DEFER_COPY_BYTES` or more are not copied here:
            ``copy(pairs)`` gets their ``(destination, source)`` arrays (``np.copyto`` with unsafe
            casting writes them), and the body is complete once it did.
        data_at: the data's offset in the body, the header padded with spaces up to it (the
            safetensors format allows trailing whitespace in the header): for a body whose images
            were put in their places first (:func:`clip_data_layout`). None when the header does
            not fit before it (nothing is allocated then); default: the header's own length,
            8-byte aligned.

    A tensor that already lies where the body holds it (same address, dtype and C-contiguous
    shape) is not copied.
    """
    head, items, offset = _header_json(tensors, metadata)
    if data_at is None:
        head += b" " * ((8 - len(head) % 8) % 8)  # data starts 8-byte aligned, as the reference writer pads
    elif 8 + len(head) <= data_at:
        head += b" " * (data_at - 8 - len(head))
    else:
        return None
    # np.empty, not bytearray: a bytearray zero-fills the whole body first, with the GIL held
    # (5 % of a serving process's GIL time on an H100 host, py-spy); every byte is written below.
    mv = memoryview(np.empty(8 + len(head) + offset, np.uint8)) if alloc is None else alloc(8 + len(head) + offset)
    mv[:8] = struct.pack("<Q", len(head))
    mv[8:8 + len(head)] = head
    pos = 8 + len(head)
    deferred = []
    for a, dt, nbytes in items:
        if nbytes:
            dst = np.frombuffer(mv[pos:pos + nbytes], dtype=dt).reshape(a.shape)
            if _in_place(dst, a):
                pass
            elif copy is not None and nbytes >= DEFER_COPY_BYTES:
                deferred.append((dst, a))
            else:
                dst[...] = a
        pos += nbytes
    if deferred:
        copy(deferred)
    return mv


def _header_json(tensors: dict[str, Any], metadata: dict[str, str]) -> tuple[bytes, list, int]:
    """A body's header JSON (unpadded), its tensors as ``(array, wire dtype, nbytes)``, and the
    data's size."""
    header: dict[str, Any] = {"__metadata__": metadata}
    items = []
    offset = 0
    for name, t in tensors.items():
        a, dt = (t if isinstance(t, tuple) else (t, t.dtype))
        dt = np.dtype(dt)
        nbytes = math.prod(a.shape) * dt.itemsize  # (Python ints: np.prod of a tuple costs ~13 us)
        header[name] = {"dtype": _ST_DTYPES[dt], "shape": list(a.shape), "data_offsets": [offset, offset + nbytes]}
        items.append((a, dt, nbytes))
        offset += nbytes
    return _json.dumps(header), items, offset


def clip_header_length(clip: Clip, *, depth_dtype: str = "float32", include_valid: bool = False,
                       include_pts3d: bool = False) -> int:
    """Bytes of a clip body's header JSON (before any padding), as :func:`encode_clip_buffer` writes it."""
    return len(_header_json(*_clip_tensors(clip, depth_dtype, include_valid, include_pts3d))[0])


def _in_place(dst: np.ndarray, src: Any) -> bool:
    """``src`` is the memory ``dst`` names, in its layout (nothing to copy)."""
    return (isinstance(src, np.ndarray) and src.dtype == dst.dtype and src.flags.c_contiguous
            and src.__array_interface__["data"][0] == dst.__array_interface__["data"][0])


CLIP_TENSORS = ("rgb", "depth", "K", "camera_pose", "valid", "pts3d")
"""The order of a clip body's tensors (those it has)."""


def clip_data_layout(num_views: int, height: int, width: int, *, depth_dtype: str = "float32",
                     include_valid: bool = False, include_pts3d: bool = False,
                     ) -> tuple[dict[str, tuple[int, tuple[int, ...], np.dtype]], int]:
    """Where a clip body's tensors lie in its data (after the header), as
    :func:`encode_clip_buffer` writes them: name -> ``(offset, shape, wire dtype)``, and the data's
    size in bytes. A caller that puts a clip's images at these offsets before the clip is encoded
    (with ``data_at``) saves their copy.

    Raises:
        InputError: an unknown ``depth_dtype``.
    """
    if depth_dtype not in DEPTH_DTYPES:
        raise InputError(f"depth_dtype must be one of {sorted(DEPTH_DTYPES)}, got {depth_dtype!r}", "depth_dtype")
    M, H, W = int(num_views), int(height), int(width)
    shapes = {"rgb": ((M, H, W, 3), np.uint8), "depth": ((M, H, W), DEPTH_DTYPES[depth_dtype]),
              "K": ((M, 3, 3), np.float32), "camera_pose": ((M, 4, 4), np.float32)}
    if include_valid:
        shapes["valid"] = ((M, H, W), np.bool_)
    if include_pts3d:
        shapes["pts3d"] = ((M, H, W, 3), np.float32)
    out, offset = {}, 0
    for name in CLIP_TENSORS:
        if name in shapes:
            shape, dt = shapes[name]
            dt = np.dtype(dt)
            out[name] = (offset, shape, dt)
            offset += math.prod(shape) * dt.itemsize
    return out, offset


def encode_clip_buffer(
    clip: Clip, *, depth_dtype: str = "float32", include_valid: bool = False, include_pts3d: bool = False,
    alloc: Callable[[int], memoryview] | None = None,
    copy: Callable[[list[tuple[np.ndarray, np.ndarray]]], None] | None = None,
    data_at: int | None = None,
) -> memoryview | None:
    """Serialise a clip into a buffer with at most one copy of its arrays (the service's hot
    path); ``alloc``, ``copy`` and ``data_at`` as in :func:`write_safetensors`."""
    tensors, metadata = _clip_tensors(clip, depth_dtype, include_valid, include_pts3d)
    return write_safetensors(tensors, metadata, alloc, copy, data_at)


def encode_clip(clip: Clip, *, depth_dtype: str = "float32", include_valid: bool = False, include_pts3d: bool = False) -> bytes:
    """Serialise a clip (see module docstring) as bytes."""
    return bytes(encode_clip_buffer(clip, depth_dtype=depth_dtype, include_valid=include_valid, include_pts3d=include_pts3d))


def _wire_depth_dtype(depth: np.ndarray, depth_dtype: str) -> type:
    """The NumPy dtype of ``depth_dtype`` for ``depth`` on the wire; float16 only when every value
    fits it (beyond 65504 a value would become inf, and then invalid)."""
    if depth_dtype not in DEPTH_DTYPES:
        raise InputError(f"depth_dtype must be one of {sorted(DEPTH_DTYPES)}, got {depth_dtype!r}", "depth_dtype")
    if depth_dtype == "float16" and depth.size and float(depth.max()) > float(np.finfo(np.float16).max):
        raise InputError(f"depth up to {float(depth.max()):.6g} does not fit float16 (max 65504): use float32",
                         "depth_dtype")
    return DEPTH_DTYPES[depth_dtype]


def _clip_tensors(clip: Clip, depth_dtype: str, include_valid: bool, include_pts3d: bool):
    arrays = clip.stacked()
    tensors = {
        "rgb": arrays["rgb"],
        # float16 is converted during the one copy into the body, not in a temporary.
        "depth": (arrays["depth"], _wire_depth_dtype(arrays["depth"], depth_dtype)),
        "K": arrays["K"].astype(np.float32, copy=False),
        "camera_pose": arrays["camera_pose"].astype(np.float32, copy=False),
    }
    if include_valid:
        tensors["valid"] = arrays["valid"]
    if include_pts3d:
        tensors["pts3d"] = np.stack([v.pts3d for v in clip.views]).astype(np.float32, copy=False)
    metadata = {
        "format": "puzzles-warp.clip",
        "version": WIRE_VERSION,
        "clip": _json.dumps(clip.meta).decode(),
        "views": _json.dumps([v.meta for v in clip.views]).decode(),
    }
    return tensors, metadata


def decode_clip(data: bytes, *, max_pixels: int = MAX_VIEW_PIXELS) -> Clip:
    """Parse a clip body back into a :class:`Clip` (depth as float32, valid = depth > 0 unless sent).

    Args:
        data: the body.
        max_pixels: largest H * W accepted per view (default: the largest view a clip can have).

    Raises:
        InputError: a body that is not a clip, or one of no view, of an empty view, or of views
            over ``max_pixels``.
    """
    tensors, meta = _load(data, "clip")
    for name in ("rgb", "depth", "K", "camera_pose"):
        if name not in tensors:
            raise InputError(f"clip body lacks tensor {name!r}", name)
    depth = tensors["depth"]
    if depth.ndim != 3 or depth.dtype not in (np.float32, np.float16):
        raise InputError(f"depth must be float32 or float16 [M, H, W], got {depth.dtype} {list(depth.shape)}", "depth")
    M, H, W = depth.shape
    # Tensors of zero bytes may declare any other dimension: [1, 2**40, 0] costs nothing here, but
    # whatever then builds per-row or per-view arrays (pixel grids, view lists) would pay for it.
    if M < 1 or H < 1 or W < 1 or H * W > max_pixels:
        raise InputError(f"depth {list(depth.shape)}: a clip needs at least one view of 1 to {max_pixels} pixels",
                         "depth")
    expected = {"rgb": ((M, H, W, 3), (np.uint8,)), "K": ((M, 3, 3), (np.float32, np.float64)),
                "camera_pose": ((M, 4, 4), (np.float32, np.float64)), "valid": ((M, H, W), (np.bool_, np.uint8)),
                "pts3d": ((M, H, W, 3), (np.float32,))}
    for name, (shape, dtypes) in expected.items():
        t = tensors.get(name)
        if t is not None and (t.shape != shape or t.dtype not in dtypes):
            raise InputError(f"{name} must be {np.dtype(dtypes[0])} {list(shape)} beside depth {list(depth.shape)}, "
                             f"got {t.dtype} {list(t.shape)}", name)
    depth = depth.astype(np.float32)
    valid = tensors["valid"].astype(bool) if "valid" in tensors else depth > 0
    try:
        clip_meta = json.loads(meta.get("clip", "{}"))
        views_meta = json.loads(meta.get("views", "[]"))
    except (TypeError, ValueError) as e:
        raise InputError(f"clip body metadata is not JSON ({e})", "body") from None
    if not isinstance(clip_meta, dict) or not isinstance(views_meta, list):
        raise InputError("clip body metadata: 'clip' must be an object and 'views' a list", "body")
    if len(views_meta) != M:
        views_meta = [{} for _ in range(M)]
    views = []
    for i in range(M):
        v = View(
            rgb=tensors["rgb"][i],
            depth=depth[i],
            valid=valid[i],
            K=tensors["K"][i].astype(np.float32),
            camera_pose=tensors["camera_pose"][i].astype(np.float32),
            meta=views_meta[i] if isinstance(views_meta[i], dict) else {},
        )
        if "pts3d" in tensors:
            v._pts3d = tensors["pts3d"][i].astype(np.float32)
        views.append(v)
    return Clip(views=views, meta=clip_meta)


def encode_frames(frames: Sequence[Frame], *, depth_dtype: str = "float32") -> bytes:
    """Serialise frames for upload (``camera_pose`` included when every frame has one)."""
    frames = list(frames)
    check_frames(frames)
    depth = np.stack([f.depth for f in frames])
    tensors = {
        "rgb": np.stack([f.rgb for f in frames]),
        "depth": depth.astype(_wire_depth_dtype(depth, depth_dtype)),
        "K": np.stack([f.K for f in frames]).astype(np.float32),
    }
    if all(f.camera_pose is not None for f in frames):
        tensors["camera_pose"] = np.stack([f.camera_pose for f in frames]).astype(np.float32)
    elif len(frames) > 1:
        raise InputError("several frames need a camera_pose each", "frames")
    return stn.save(tensors, metadata={"format": "puzzles-warp.frames", "version": WIRE_VERSION})


def decode_frames(data: bytes, *, max_frames: int = 256, max_pixels: int = 4096 * 4096) -> list[Frame]:
    """Parse and validate an uploaded frames body; every problem is an :class:`InputError`.

    Args:
        data: the request body.
        max_frames: largest N accepted.
        max_pixels: largest H * W accepted per frame.
    """
    _, meta_peek = _header(data)
    shapes = {k: v.get("shape") for k, v in meta_peek.items() if k != "__metadata__" and isinstance(v, dict)}
    # Check declared shapes before allocating anything: a small body may declare huge tensors.
    for name, shape in shapes.items():
        if not isinstance(shape, list) or any(not isinstance(s, int) or s < 0 for s in shape):
            raise InputError(f"tensor {name!r} has an invalid shape", name)
    if "rgb" in shapes and len(shapes["rgb"]) == 4:
        n, h, w, _ = shapes["rgb"]
        if n > max_frames:
            raise InputError(f"{n} frames exceed the limit of {max_frames}", "rgb")
        if h * w > max_pixels:
            raise InputError(f"frame size {h}x{w} exceeds the limit of {max_pixels} pixels", "rgb")
    tensors, meta = _load(data, "frames")
    for name in ("rgb", "depth", "K"):
        if name not in tensors:
            raise InputError(f"frames body lacks tensor {name!r}", name)
    extra = set(tensors) - {"rgb", "depth", "K", "camera_pose"}
    if extra:
        raise InputError(f"unexpected tensors {sorted(extra)}", sorted(extra)[0])
    rgb = tensors["rgb"]
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise InputError(f"rgb must be uint8 [N, H, W, 3], got {rgb.dtype} {list(rgb.shape)}", "rgb")
    N = rgb.shape[0]
    if N == 0:
        raise InputError("at least one frame is required", "rgb")
    depth = tensors["depth"]
    if depth.shape != rgb.shape[:3]:
        raise InputError(f"depth shape {list(depth.shape)} does not match rgb {list(rgb.shape[:3])}", "depth")
    if depth.dtype == np.uint16:
        scale = meta.get("depth_scale")
        try:
            scale = float(scale)
        except (TypeError, ValueError):
            raise InputError("uint16 depth needs a numeric metadata entry 'depth_scale'", "depth_scale") from None
        if not np.isfinite(scale) or scale <= 0:
            raise InputError("depth_scale must be a positive number", "depth_scale")
        depth = depth.astype(np.float32) / np.float32(scale)
    elif depth.dtype not in (np.float32, np.float16, np.float64):
        raise InputError(f"depth must be float32, float16 or uint16 with depth_scale, got {depth.dtype}", "depth")
    K = tensors["K"]
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (N, 3, 3))
    if K.shape != (N, 3, 3):
        raise InputError(f"K must be [N, 3, 3] or [3, 3], got {list(K.shape)}", "K")
    pose = tensors.get("camera_pose")
    if pose is None and N > 1:
        raise InputError("camera_pose [N, 4, 4] is required for several frames", "camera_pose")
    if pose is not None and pose.shape != (N, 4, 4):
        raise InputError(f"camera_pose must be [N, 4, 4], got {list(pose.shape)}", "camera_pose")
    frames = []
    for i in range(N):
        try:
            frames.append(Frame(rgb=rgb[i], depth=depth[i], K=K[i], camera_pose=None if pose is None else pose[i]))
        except InputError as e:
            raise e.prefixed(f"frames[{i}]") from None
    return frames


def scene_id(frames: Sequence[Frame]) -> str:
    """Content address of frames: SHA-256 over their validated arrays (same frames, same id)."""
    h = hashlib.sha256(b"puzzles-warp.scene.v1")
    for f in frames:
        h.update(struct.pack("<II", f.height, f.width))
        h.update(np.ascontiguousarray(f.rgb).tobytes())
        h.update(np.ascontiguousarray(f.depth, dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(f.K, dtype=np.float32).tobytes())
        h.update(np.ascontiguousarray(f.pose, dtype=np.float32).tobytes())
    return h.hexdigest()[:32]


def _header(data: bytes) -> tuple[int, dict]:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError("body must be bytes", "body")
    if len(data) < 8:
        raise InputError("body is not safetensors: shorter than its 8-byte header length", "body")
    (n,) = struct.unpack("<Q", bytes(data[:8]))
    if n > len(data) - 8 or n > 100_000_000:
        raise InputError("body is not safetensors: header length beyond the body", "body")
    try:
        header = json.loads(bytes(data[8:8 + n]))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise InputError("body is not safetensors: header is not JSON", "body") from None
    if not isinstance(header, dict):
        raise InputError("body is not safetensors: header is not an object", "body")
    return n, header


def _load(data: bytes, kind: str) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    _, header = _header(data)
    meta = header.get("__metadata__") or {}
    if not isinstance(meta, dict):
        raise InputError("safetensors metadata must be an object of strings", "body")
    fmt = meta.get("format")
    if fmt is not None and fmt != f"puzzles-warp.{kind}":
        raise InputError(f"body holds {fmt!r}, expected puzzles-warp.{kind}", "body")
    for name, entry in header.items():
        dtype = entry.get("dtype") if isinstance(entry, dict) and name != "__metadata__" else None
        if dtype is not None and dtype not in _NUMPY_ST_DTYPES:
            # (safetensors' NumPy loader fails on these with a bare KeyError)
            raise InputError(f"tensor {name!r} has dtype {dtype!r}, which NumPy cannot hold; "
                             f"use one of {sorted(_NUMPY_ST_DTYPES)}", name)
    try:
        tensors = stn.load(bytes(data))
    except SafetensorError as e:
        raise InputError(f"body is not valid safetensors: {e}", "body") from None
    return tensors, meta
