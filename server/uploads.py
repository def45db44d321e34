"""Request bodies: bounded reading, content types, multipart parsing and frame decoding.

Everything here treats the body as hostile: sizes are checked before anything is allocated for
them (the Content-Length header, then a running count while the body streams in; the dimensions
declared in PNG/JPEG/.npy headers before decoding), images are decoded by OpenCV only after their
header passed, ``.npy`` is read with ``allow_pickle=False``, and every failure is an
:class:`ApiError` (400/413/415/422), never an unhandled exception.

Scene upload as ``multipart/form-data`` (one of two layouts):

* a part ``frames``: a frames safetensors body (as ``codec.encode_frames`` writes);
* or parts ``color`` (N files, PNG or JPEG, in frame order), ``depth`` (N files, 16-bit PNG with a
  ``depth_scale`` field, raw / depth_scale = depth, or ``.npy`` float16/32/64 ``[H, W]`` in depth
  units), optional ``depth_scale`` (text, positive number), and ``cameras`` (JSON: a list of N
  objects ``{"K": [[3x3]]}`` or ``{"fx", "fy", "cx", "cy"}``, each with ``"camera_pose": [[4x4]]``
  camera-to-world, required when N > 1).
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import struct
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError
from python_multipart.multipart import MultipartParser, parse_options_header
from starlette.requests import ClientDisconnect, Request

from puzzles_warp import codec
from puzzles_warp.errors import InputError
from puzzles_warp.types import Frame

from .errors import ApiError, from_input_error

MAX_PARTS = 4096
_PNG_SIG = b"\x89PNG\r\n\x1a\n"
_NPY_SIG = b"\x93NUMPY"
JSON_TYPES = ("application/json",)
FRAMES_TYPES = (codec.FRAMES_MEDIA_TYPE, "application/octet-stream")


def media_type(request: Request) -> str:
    """The request's media type, lower case, without parameters ('' when absent)."""
    return request.headers.get("content-type", "").split(";", 1)[0].strip().lower()


def require_media_type(request: Request, allowed: tuple[str, ...]) -> str:
    mt = media_type(request)
    if mt not in allowed and not (mt.endswith("+json") and "application/json" in allowed):
        got = f"'{mt}'" if mt else "no Content-Type"
        raise ApiError(415, f"expected Content-Type {' or '.join(allowed)}, got {got}", "Content-Type")
    return mt


async def read_body(request: Request, limit: int, timeout_s: float | None = None) -> bytes:
    """The whole body, refused with 413 as soon as it is known to exceed ``limit`` bytes.

    A declared Content-Length over the limit is refused before reading anything; a body without
    one (chunked) is counted as it streams in and refused the moment the count passes the limit.
    A body that stops arriving for ``timeout_s`` seconds is refused with 408.
    """
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            n = int(declared)
        except ValueError:
            raise ApiError(400, "Content-Length is not an integer", "Content-Length") from None
        if n > limit:
            raise _too_large(limit)
    chunks: list[bytes] = []
    size = 0
    loop = asyncio.get_running_loop()
    try:
        # One timer for the whole body, pushed back at each chunk (asyncio.wait_for around each
        # chunk cost ~60 us a request in tasks on the dev box; this ~15).
        async with asyncio.timeout(timeout_s) as stall:
            async for chunk in request.stream():
                if timeout_s is not None:
                    stall.reschedule(loop.time() + timeout_s)
                size += len(chunk)
                if size > limit:
                    raise _too_large(limit)
                if chunk:
                    chunks.append(chunk)
    except TimeoutError:
        raise ApiError(408, f"the request body stopped arriving for {timeout_s:g} s ({size} bytes received)", "body",
                       code="request_timeout", headers={"Connection": "close"}) from None
    except ClientDisconnect:
        raise client_gone("before its request body arrived") from None
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


CLIENT_GONE = 499
"""Status recorded (nginx's convention) for a request whose client disconnected before it was
answered; nobody reads it."""


def client_gone(when: str) -> ApiError:
    return ApiError(CLIENT_GONE, f"the client disconnected {when}", None, code="client_closed")


def _too_large(limit: int) -> ApiError:
    # Connection: close, as the rest of the body is left unread.
    return ApiError(413, f"request body exceeds the limit of {limit} bytes", "body",
                    headers={"Connection": "close"})


def parse_json(body: bytes, field: str = "body") -> Any:
    if not body:
        raise ApiError(400, "empty body; expected JSON", field, code="malformed")
    try:
        return json.loads(body)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, bad UTF-8, ints beyond 4300 digits
        raise ApiError(400, f"body is not valid JSON: {e}", field, code="malformed") from None


# --- multipart --------------------------------------------------------------------------------
@dataclass
class Part:
    name: str
    filename: str | None
    content_type: str | None
    data: bytes


def parse_multipart(body: bytes, content_type: str, max_parts: int = MAX_PARTS) -> list[Part]:
    """Split a complete multipart/form-data body into its parts (400 when malformed)."""
    _, options = parse_options_header(content_type)
    boundary = options.get(b"boundary")
    if not boundary:
        raise ApiError(400, "multipart Content-Type lacks a boundary", "Content-Type", code="malformed")
    parts: list[Part] = []
    state: dict[str, Any] = {"headers": {}, "field": b"", "value": b"", "data": [], "ended": False}

    def on_part_begin() -> None:
        if len(parts) >= max_parts:
            raise ApiError(400, f"more than {max_parts} multipart parts", "body", code="malformed")
        state["headers"] = {}
        state["data"] = []

    def on_header_field(data: bytes, start: int, end: int) -> None:
        state["field"] += data[start:end]

    def on_header_value(data: bytes, start: int, end: int) -> None:
        state["value"] += data[start:end]

    def on_header_end() -> None:
        state["headers"][state["field"].decode("latin-1").strip().lower()] = state["value"].decode("latin-1").strip()
        state["field"] = b""
        state["value"] = b""

    def on_part_data(data: bytes, start: int, end: int) -> None:
        state["data"].append(data[start:end])

    def on_part_end() -> None:
        headers = state["headers"]
        disp, params = parse_options_header(headers.get("content-disposition", ""))
        name = params.get(b"name")
        if disp != b"form-data" or name is None:
            raise ApiError(400, "every multipart part needs Content-Disposition: form-data; name=...", "body",
                           code="malformed")
        filename = params.get(b"filename")
        ctype = headers.get("content-type")
        parts.append(Part(name=name.decode("utf-8", "replace"), filename=None if filename is None else filename.decode("utf-8", "replace"),
                          content_type=None if ctype is None else ctype.split(";", 1)[0].strip().lower(),
                          data=b"".join(state["data"])))

    def on_end() -> None:
        state["ended"] = True

    parser = MultipartParser(boundary, {
        "on_part_begin": on_part_begin, "on_header_field": on_header_field, "on_header_value": on_header_value,
        "on_header_end": on_header_end, "on_part_data": on_part_data, "on_part_end": on_part_end, "on_end": on_end,
    })
    try:
        parser.write(body)
        parser.finalize()
    except ApiError:
        raise
    except Exception as e:  # python-multipart raises its own errors (and ValueError) on bad input
        raise ApiError(400, f"malformed multipart body: {e}", "body", code="malformed") from None
    if not state["ended"]:
        raise ApiError(400, "multipart body ends before its closing boundary", "body", code="malformed")
    return parts


# --- image and array decoding -----------------------------------------------------------------
def image_header(data: bytes, field: str) -> tuple[str, int, int, int]:
    """(format, height, width, PNG bit depth or 8) from the file header alone."""
    if data[:8] == _PNG_SIG:
        if len(data) < 33 or data[12:16] != b"IHDR":
            raise ApiError(400, "truncated PNG header", field, code="malformed")
        w, h = struct.unpack(">II", data[16:24])
        return "png", h, w, data[24]
    if data[:2] == b"\xff\xd8":
        i = 2
        n = len(data)
        while i + 4 <= n:
            if data[i] != 0xFF:
                break
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
                i += 2
                continue
            (seglen,) = struct.unpack(">H", data[i + 2:i + 4])
            if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
                if i + 9 > n:
                    break
                h, w = struct.unpack(">HH", data[i + 5:i + 9])
                return "jpeg", h, w, 8
            if seglen < 2:
                break
            i += 2 + seglen
        raise ApiError(400, "JPEG without a readable frame header", field, code="malformed")
    raise ApiError(415, "expected a PNG or JPEG file", field, code="unsupported_media_type")


def _check_size(h: int, w: int, max_pixels: int, field: str) -> None:
    if h < 1 or w < 1:
        raise ApiError(422, f"image size {h}x{w} is empty", field)
    if h * w > max_pixels:
        raise ApiError(422, f"image size {h}x{w} exceeds the limit of {max_pixels} pixels", field)


def decode_color(data: bytes, max_pixels: int, field: str) -> np.ndarray:
    _, h, w, _ = image_header(data, field)
    _check_size(h, w, max_pixels, field)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.shape[:2] != (h, w):
        raise ApiError(400, "the image does not decode (truncated or corrupt)", field, code="malformed")
    return np.ascontiguousarray(img[:, :, ::-1])


def decode_depth(data: bytes, depth_scale: float | None, max_pixels: int, field: str) -> np.ndarray:
    """Depth in depth units: a 16-bit PNG divided by ``depth_scale``, or a float ``.npy``."""
    if data[:6] == _NPY_SIG:
        return _decode_npy(data, max_pixels, field)
    fmt, h, w, bits = image_header(data, field)
    if fmt != "png":
        raise ApiError(415, "depth must be a 16-bit PNG or a .npy array (JPEG is lossy)", field,
                       code="unsupported_media_type")
    if bits != 16:
        raise ApiError(422, f"depth PNG must be 16-bit, got {bits}-bit", field)
    _check_size(h, w, max_pixels, field)
    if depth_scale is None:
        raise ApiError(422, "16-bit PNG depth needs a depth_scale field (raw / depth_scale = depth)", "depth_scale")
    raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.shape[:2] != (h, w):
        raise ApiError(400, "the depth PNG does not decode (truncated or corrupt)", field, code="malformed")
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise ApiError(422, f"depth PNG must be single-channel 16-bit, got {raw.dtype} with shape {raw.shape}", field)
    return raw.astype(np.float32) / np.float32(depth_scale)


def _decode_npy(data: bytes, max_pixels: int, field: str) -> np.ndarray:
    f = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise ValueError(f"unsupported .npy version {version}")
    except Exception as e:  # numpy raises ValueError/SyntaxError/... on hostile headers
        raise ApiError(400, f"not a valid .npy file: {e}", field, code="malformed") from None
    if dtype.hasobject:
        raise ApiError(422, "object arrays are not accepted", field)
    if dtype.kind != "f" or dtype.itemsize not in (2, 4, 8):
        raise ApiError(422, f".npy depth must be float16, float32 or float64, got {dtype}", field)
    if len(shape) != 2:
        raise ApiError(422, f".npy depth must be [H, W], got shape {list(shape)}", field)
    _check_size(int(shape[0]), int(shape[1]), max_pixels, field)
    if len(data) - f.tell() < math.prod(shape) * dtype.itemsize:
        raise ApiError(400, ".npy file is shorter than its header declares", field, code="malformed")
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:
        raise ApiError(400, f"not a valid .npy file: {e}", field, code="malformed") from None
    return np.ascontiguousarray(arr)


class _Camera(BaseModel):
    model_config = ConfigDict(extra="forbid")
    K: list[list[float]] | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    camera_pose: list[list[float]] | None = None


def parse_cameras(data: bytes, n: int) -> list[tuple[np.ndarray, np.ndarray | None]]:
    doc = parse_json(data, "cameras")
    if isinstance(doc, dict) and n == 1:
        doc = [doc]
    if not isinstance(doc, list):
        raise ApiError(422, "cameras must be a JSON list with one object per frame", "cameras")
    if len(doc) != n:
        raise ApiError(422, f"cameras lists {len(doc)} cameras for {n} frames", "cameras")
    out = []
    for i, item in enumerate(doc):
        f = f"cameras[{i}]"
        try:
            cam = _Camera.model_validate(item)
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(p) for p in err.get("loc", ()))
            raise ApiError(422, f"{loc or 'camera'}: {err['msg']}", f"{f}.{loc}" if loc else f) from None
        if cam.K is not None:
            try:
                K = np.array(cam.K, dtype=np.float64)
            except ValueError:
                raise ApiError(422, "K must be a 3x3 list of numbers", f"{f}.K") from None
            if any(v is not None for v in (cam.fx, cam.fy, cam.cx, cam.cy)):
                raise ApiError(422, "give either K or fx, fy, cx, cy, not both", f)
        elif all(v is not None for v in (cam.fx, cam.fy, cam.cx, cam.cy)):
            K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1]], dtype=np.float64)
        else:
            raise ApiError(422, "each camera needs K or all of fx, fy, cx, cy", f)
        pose = None
        if cam.camera_pose is not None:
            try:
                pose = np.array(cam.camera_pose, dtype=np.float64)
            except ValueError:
                raise ApiError(422, "camera_pose must be a 4x4 list of numbers", f"{f}.camera_pose") from None
        out.append((K, pose))
    return out


def frames_from_safetensors(body: bytes, max_frames: int, max_pixels: int) -> list[Frame]:
    try:
        return codec.decode_frames(body, max_frames=max_frames, max_pixels=max_pixels)
    except InputError as e:
        raise from_input_error(e) from None


def frames_from_parts(parts: list[Part], max_frames: int, max_pixels: int, *, extra: tuple[str, ...] = ()) -> list[Frame]:
    """Frames of a multipart upload (either layout of the module docstring).

    Args:
        parts: the parsed parts.
        extra: other part names the caller handles (ignored here; anything else is a 422).
    """
    known = {"frames", "color", "depth", "depth_scale", "cameras", *extra}
    for p in parts:
        if p.name not in known:
            raise ApiError(422, f"unexpected multipart part {p.name!r} (expected {sorted(known)})", p.name)
    by_name: dict[str, list[Part]] = {}
    for p in parts:
        by_name.setdefault(p.name, []).append(p)
    if "frames" in by_name:
        if len(by_name["frames"]) != 1 or any(k in by_name for k in ("color", "depth", "depth_scale", "cameras")):
            raise ApiError(422, "a 'frames' part comes alone (not with color/depth/cameras parts)", "frames")
        return frames_from_safetensors(by_name["frames"][0].data, max_frames, max_pixels)
    colors = by_name.get("color", [])
    depths = by_name.get("depth", [])
    if not colors:
        raise ApiError(422, "multipart upload needs a 'frames' part or 'color', 'depth' and 'cameras' parts", "color")
    if len(colors) != len(depths):
        raise ApiError(422, f"{len(colors)} color parts but {len(depths)} depth parts", "depth")
    if len(colors) > max_frames:
        raise ApiError(422, f"{len(colors)} frames exceed the limit of {max_frames}", "color")
    if len(by_name.get("cameras", [])) != 1:
        raise ApiError(422, "exactly one 'cameras' JSON part is required", "cameras")
    scale = None
    if "depth_scale" in by_name:
        if len(by_name["depth_scale"]) != 1:
            raise ApiError(422, "give depth_scale once", "depth_scale")
        try:
            scale = float(by_name["depth_scale"][0].data.decode("ascii").strip())
        except (UnicodeDecodeError, ValueError):
            raise ApiError(422, "depth_scale must be a number", "depth_scale") from None
        if not math.isfinite(scale) or scale <= 0:
            raise ApiError(422, "depth_scale must be a positive finite number", "depth_scale")
    cameras = parse_cameras(by_name["cameras"][0].data, len(colors))
    if len(colors) > 1 and any(pose is None for _, pose in cameras):
        raise ApiError(422, "several frames need a camera_pose each", "cameras")
    frames = []
    for i, (c, d, (K, pose)) in enumerate(zip(colors, depths, cameras)):
        rgb = decode_color(c.data, max_pixels, f"color[{i}]")
        depth = decode_depth(d.data, scale, max_pixels, f"depth[{i}]")
        try:
            frames.append(Frame(rgb=rgb, depth=depth, K=K, camera_pose=pose))
        except InputError as e:
            raise from_input_error(e.prefixed(f"frames[{i}]")) from None
    return frames
