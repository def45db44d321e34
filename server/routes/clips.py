"""Clips: the hot path ``POST /v1/scenes/{id}/clips`` and the one-shot ``POST /v1/clips``.

A clip request is JSON ``{"seed": int, "params": {...ClipParams}, "depth_dtype": "float32" |
"float16", "include_valid": bool, "include_pts3d": bool}``. The answer is the clip as safetensors
(``codec.CLIP_MEDIA_TYPE``), or its contact sheet as PNG for ``Accept: image/png``. The body is the
encoded bytes as they are (no JSON wrapping). The executor's worker encodes clip bodies right
after their batch (``encoding.encode_on_worker``); contact sheets are drawn in a thread, off the
event loop.
"""

from __future__ import annotations

import asyncio
import math
import time
from typing import Any, Awaitable, Literal

from fastapi import APIRouter, Depends, Request, Response
from pydantic import BaseModel, ConfigDict, Field, StrictBool, StrictInt, ValidationError
from starlette.concurrency import run_in_threadpool

from puzzles_warp import ClipParams, codec
from puzzles_warp.errors import InputError
from puzzles_warp.rng import SEED_MAX

from ..app import Service, check_scene_id, get_service
from ..errors import ApiError, Draining, SceneNotFound, from_input_error
from ..encoding import PNG, ClipEncoding, encode_body
from ..executor import ClipJob, ClipResult
from ..settings import Settings
from ..uploads import JSON_TYPES, client_gone, parse_json, read_body, require_media_type
from .scenes import ERROR_RESPONSES, decode_upload

router = APIRouter(tags=["clips"])

class ClipRequest(BaseModel):
    """Body of a clip request."""

    model_config = ConfigDict(extra="forbid")

    seed: StrictInt = Field(ge=0, le=SEED_MAX)
    """The clip's seed: the same scene, params and seed give the same clip (on one device)."""
    params: dict[str, Any] | None = None
    """ClipParams fields (unknown fields are refused); omitted: the paper's defaults."""
    depth_dtype: Literal["float32", "float16"] = "float32"
    """float16 halves the depth bytes (about 1e-3 relative precision)."""
    include_valid: StrictBool = False
    """Send the valid mask (otherwise implied by depth > 0)."""
    include_pts3d: StrictBool = False
    """Send world points (otherwise the client derives them from depth, K and pose)."""


_CLIP_REQUEST_SCHEMA = ClipRequest.model_json_schema()
_CLIP_REQUEST_SCHEMA["properties"]["params"] = ClipParams.model_json_schema()
_CLIP_RESPONSES = {
    200: {"description": "the clip", "content": {codec.CLIP_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
                                                 PNG: {"schema": {"type": "string", "format": "binary"}}}},
    404: {"description": "unknown scene"},
    406: {"description": "Accept names neither the clip media type nor image/png"},
    504: {"description": "the deadline passed while the job was queued"},
    **ERROR_RESPONSES,
}


def parse_clip_request(doc: Any, settings: Settings, prefix: str = "") -> tuple[ClipRequest, ClipParams]:
    """Validate a decoded JSON clip request against the model and the configured maxima (422)."""
    try:
        req = ClipRequest.model_validate(doc)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(p) for p in err.get("loc", ()))
        raise ApiError(422, f"{loc or 'body'}: {err['msg']}", prefix + loc if loc else (prefix.rstrip(".") or "body")) from None
    try:
        params = ClipParams.parse(req.params)
    except InputError as e:
        raise from_input_error(InputError(e.message, prefix + (e.field or "params"))) from None
    if params.num_views > settings.max_views:
        raise ApiError(422, f"num_views {params.num_views} exceeds the limit of {settings.max_views}", prefix + "params.num_views")
    if max(params.resolution) > settings.max_resolution:
        raise ApiError(422, f"resolution {list(params.resolution)} exceeds the limit of {settings.max_resolution} per side",
                       prefix + "params.resolution")
    for name, limit in (("box_candidates", settings.max_box_candidates),
                        ("rotation_candidates", settings.max_rotation_candidates),
                        ("coverage_samples", settings.max_coverage_samples)):
        # Planning work: one request must not hold its worker's batch for the others.
        if getattr(params, name) > limit:
            raise ApiError(422, f"{name} {getattr(params, name)} exceeds the limit of {limit}", prefix + "params." + name)
    if params.output_pixels > settings.max_clip_pixels:
        raise ApiError(422, f"num_views x resolution is {params.output_pixels} output pixels, over the limit of {settings.max_clip_pixels} "
                       "a clip (ask for fewer views or smaller ones)", prefix + "params")
    return req, params


def negotiate(request: Request) -> str:
    """``"clip"`` or ``"png"`` from the Accept header (q-values honoured), else 406."""
    accept = request.headers.get("accept", "")
    if not accept.strip():
        return "clip"
    best, best_q = None, 0.0
    for i, item in enumerate(accept.split(",")):
        mt, *params = [p.strip() for p in item.split(";")]
        q = 1.0
        for p in params:
            if p[:2].lower() == "q=":  # (parameter names are case-insensitive, RFC 9110)
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
                q = min(q, 1.0) if math.isfinite(q) else 0.0
        mt = mt.lower()
        kind = {codec.CLIP_MEDIA_TYPE: "clip", "application/octet-stream": "clip", "application/*": "clip",
                "*/*": "clip", PNG: "png", "image/*": "png"}.get(mt)
        if kind is not None and q > best_q:
            best, best_q = kind, q
    if best is None:
        raise ApiError(406, f"cannot answer Accept: {accept!r}; offer {codec.CLIP_MEDIA_TYPE} or {PNG}", "Accept")
    return best


def deadline_of(request: Request, settings: Settings) -> float:
    timeout = settings.request_timeout_s
    header = request.headers.get("x-request-timeout-ms")
    if header is not None:
        try:
            ms = float(header)
        except ValueError:
            raise ApiError(422, "X-Request-Timeout-Ms must be a number of milliseconds", "X-Request-Timeout-Ms") from None
        if not ms > 0:
            raise ApiError(422, "X-Request-Timeout-Ms must be positive", "X-Request-Timeout-Ms")
        timeout = min(timeout, ms / 1000.0)
    return time.monotonic() + timeout


def encoding_of(req: ClipRequest, kind: str) -> ClipEncoding:
    return ClipEncoding(kind, req.depth_dtype, req.include_valid, req.include_pts3d)


async def unless_disconnected(request: Request, work: Awaitable[ClipResult]) -> ClipResult:
    """Await ``work``, cancelling it when the client disconnects meanwhile.

    uvicorn does not cancel a handler whose client went away. Cancelled here, the job is skipped by
    the executor if it is still queued (with pipeline workers a cancel frame tells the worker), so
    a trainer that gives up on a slow server does not leave its work behind.
    """
    job = asyncio.ensure_future(work)
    watcher = asyncio.ensure_future(_disconnected(request))
    try:
        await asyncio.wait((job, watcher), return_when=asyncio.FIRST_COMPLETED)
        if job.done():
            return job.result()
        job.cancel()
        # An answer that came in the same loop step may still win over the cancellation: it is
        # nobody's now, so take it off the task (else asyncio logs it as never retrieved).
        job.add_done_callback(lambda t: t.cancelled() or t.exception())
        raise client_gone("before its clip was made")
    finally:
        watcher.cancel()
        if not job.done():
            job.cancel()


async def _disconnected(request: Request) -> None:
    # The body was read already: the next ASGI message is the disconnect (uvicorn sends it when the
    # connection closes, or once the response is complete; by then this task is cancelled).
    while (await request.receive())["type"] != "http.disconnect":
        pass


async def respond(service: Service, scene_id: str, result: ClipResult, enc: ClipEncoding, started: float) -> Response:
    """The clip's response; ``started``: when its handler began (``time.perf_counter``)."""
    if result.body is not None:
        # Encoded by the worker thread (encoding.encode_on_worker) or a pipeline worker, which timed it.
        body, dt = result.body, result.encode_s
    else:
        result.clip.meta["scene_id"] = scene_id
        t0 = time.perf_counter()
        body = await run_in_threadpool(encode_body, result.clip, result.sources, enc)
        dt = time.perf_counter() - t0
        service.metrics.encode.observe(dt)
    # (link: with pipeline workers, the round trip to the worker beyond its own stages; app: this
    # handler from its start, the request's body read included, to its response.)
    link = "" if result.link_s is None else f", link;dur={result.link_s * 1e3:.2f}"
    headers = {
        "Server-Timing": f"queue;dur={result.queue_wait_s * 1e3:.2f}, compute;dur={result.compute_s * 1e3:.2f}, "
                         f"encode;dur={dt * 1e3:.2f}{link}, app;dur={(time.perf_counter() - started) * 1e3:.2f}",
        "X-Batch-Size": str(result.batch_size),
        "X-Scene-Id": scene_id,
    }
    if result.device:
        headers["X-Device"] = result.device
    if result.worker is not None:
        headers["X-Worker"] = str(result.worker)
    return Response(content=body, media_type=enc.media_type, headers=headers)


@router.post("/v1/scenes/{scene_id}/clips", summary="One clip of an uploaded scene (the hot path)",
             response_class=Response, responses=_CLIP_RESPONSES,
             openapi_extra={"requestBody": {"required": True, "content": {"application/json": {"schema": _CLIP_REQUEST_SCHEMA}}}})
async def scene_clip(scene_id: str, request: Request, service: Service = Depends(get_service)) -> Response:
    started = time.perf_counter()
    settings = service.settings
    check_scene_id(scene_id)
    if service.executor.draining:
        raise Draining(settings.retry_after_s)
    kind = negotiate(request)
    require_media_type(request, JSON_TYPES)
    deadline = deadline_of(request, settings)
    body = await read_body(request, settings.max_json_bytes, settings.body_timeout_s)
    req, params = parse_clip_request(parse_json(body), settings)
    frames = None
    if not service.holds(scene_id):
        frames = await service.stored_frames(scene_id)
        if frames is None:
            raise SceneNotFound(scene_id)
    enc = encoding_of(req, kind)
    result = await unless_disconnected(request, service.executor.submit(
        ClipJob(scene_id, params, req.seed, deadline, frames=frames, cache=True, encoding=enc,
                stored=frames is not None)))
    return await respond(service, scene_id, result, enc, started)


@router.post("/v1/clips", summary="One-shot: frames and clip request in one multipart request",
             response_class=Response, responses=_CLIP_RESPONSES,
             openapi_extra={"requestBody": {"required": True, "content": {"multipart/form-data": {"schema": {
                 "type": "object", "required": ["request"], "properties": {
                     "request": {**_CLIP_REQUEST_SCHEMA, "description": "the clip request as a JSON part"},
                     "frames": {"type": "string", "format": "binary", "description": "frames safetensors"},
                     "color": {"type": "array", "items": {"type": "string", "format": "binary"}},
                     "depth": {"type": "array", "items": {"type": "string", "format": "binary"}},
                     "depth_scale": {"type": "number"},
                     "cameras": {"type": "string"}}}}}}})
async def one_shot_clip(request: Request, service: Service = Depends(get_service)) -> Response:
    """Multipart: a ``request`` JSON part (the clip request) and the frames as in a scene upload
    (a ``frames`` safetensors part, or ``color``/``depth``/``cameras`` parts). The scene is prepared
    for this batch only: it is not cached, not stored (upload it for repeated use)."""
    started = time.perf_counter()
    settings = service.settings
    if service.executor.draining:
        raise Draining(settings.retry_after_s)
    kind = negotiate(request)
    require_media_type(request, ("multipart/form-data",))
    deadline = deadline_of(request, settings)
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
    frames, sid, extras = await run_in_threadpool(
        decode_upload, body, "multipart/form-data", request.headers.get("content-type", ""), settings, ("request",))
    del body
    if "request" not in extras:
        raise ApiError(422, "the one-shot request needs a 'request' JSON part", "request")
    req, params = parse_clip_request(parse_json(extras["request"].data, "request"), settings, prefix="request.")
    enc = encoding_of(req, kind)
    result = await unless_disconnected(request, service.executor.submit(
        ClipJob(sid, params, req.seed, deadline, frames=frames, cache=False, encoding=enc)))
    return await respond(service, sid, result, enc, started)

