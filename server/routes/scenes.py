"""Scenes: upload once (content-addressed, idempotent), inspect, delete."""

from __future__ import annotations

import logging
import time

from fastapi import APIRouter, Depends, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from puzzles_warp import codec
from puzzles_warp.errors import InputError
from puzzles_warp.types import Frame, check_frames

from ..app import Service, check_scene_id, get_service
from ..errors import ApiError, Draining, StoreUnavailable, from_input_error
from ..executor import PrepareJob
from ..settings import Settings
from ..uploads import FRAMES_TYPES, frames_from_parts, frames_from_safetensors, parse_multipart, read_body, require_media_type

log = logging.getLogger("puzzles_warp.server")
router = APIRouter(prefix="/v1/scenes", tags=["scenes"])

ERROR_RESPONSES = {
    400: {"description": "malformed body or scene id"},
    401: {"description": "missing or wrong bearer token"},
    413: {"description": "body over max_body_bytes"},
    415: {"description": "unsupported Content-Type"},
    422: {"description": "invalid values (shapes, dtypes, non-finite or non-rigid cameras, limits)"},
    429: {"description": "queue full (Retry-After)"},
    503: {"description": "draining, or the scene store unavailable (Retry-After)"},
}

_PASSING = frozenset({429, 503, 504})
"""Statuses of a scene preparation that failed for a passing reason (a full queue, a lost worker,
draining, queued past its deadline), not because of the frames."""

_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": "Frames as a safetensors body (codec.encode_frames), or multipart/form-data with either a "
                       "'frames' safetensors part, or 'color' (PNG/JPEG) and 'depth' (16-bit PNG + 'depth_scale', or "
                       ".npy float) parts per frame plus a 'cameras' JSON part.",
        "content": {
            codec.FRAMES_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {"schema": {"type": "object", "properties": {
                "frames": {"type": "string", "format": "binary"},
                "color": {"type": "array", "items": {"type": "string", "format": "binary"}},
                "depth": {"type": "array", "items": {"type": "string", "format": "binary"}},
                "depth_scale": {"type": "number"},
                "cameras": {"type": "string", "description": 'JSON list: [{"K": [[...]], "camera_pose": [[...]]}]'},
            }}},
        },
    }
}


def decode_upload(body: bytes, media_type: str, content_type: str, settings: Settings,
                  extra_parts: tuple[str, ...] = ()) -> tuple[list[Frame], str, dict]:
    """Frames, their content address and the parts named in ``extra_parts`` (blocking; run it in a
    thread). Unexpected decoder failures on hostile input become 400, never 500."""
    try:
        extras: dict = {}
        if media_type == "multipart/form-data":
            parts = parse_multipart(body, content_type)
            for p in parts:
                if p.name in extra_parts:
                    if p.name in extras:
                        raise ApiError(422, f"give the {p.name!r} part once", p.name)
                    extras[p.name] = p
            frames = frames_from_parts([p for p in parts if p.name not in extra_parts], settings.max_frames,
                                       settings.max_pixels, extra=extra_parts)
        else:
            frames = frames_from_safetensors(body, settings.max_frames, settings.max_pixels)
        check_frames(frames)  # (one size: before the content address, and before a pool's encode)
        if not any(f.valid.any() for f in frames):
            # The library renders such a scene (every view empty, every mask false); a service that
            # stored it would answer 200 with clips no trainer can learn from.
            raise ApiError(422, "no frame has a valid depth pixel (finite, > 0 and <= 1e6): every view of "
                                "every clip would be empty", "depth", code="no_valid_depth")
        return frames, codec.scene_id(frames), extras
    except ApiError:
        raise
    except InputError as e:
        raise from_input_error(e) from None
    except Exception as e:
        log.warning("upload failed to decode", exc_info=True)
        raise ApiError(400, f"the body could not be decoded ({type(e).__name__})", "body", code="malformed") from None


@router.post("", status_code=201, summary="Upload frames once; answers the scene's content-addressed id",
             openapi_extra=_UPLOAD_BODY,
             responses={200: {"description": "the scene already existed (same frames, same id)"},
                        201: {"description": "the scene was created"},
                        507: {"description": "the store could not hold the scene (it is not kept)"}, **ERROR_RESPONSES})
async def upload_scene(request: Request, service: Service = Depends(get_service)) -> JSONResponse:
    """201 when this upload created the scene, 200 when it already existed (resident or stored):
    the same frames always give the same id and the same body. The answer is sent once the scene is
    in the store (when there is one), so any other HTTP worker process can serve it from then on."""
    settings = service.settings
    if service.executor.draining:
        raise Draining(settings.retry_after_s)
    mt = require_media_type(request, FRAMES_TYPES + ("multipart/form-data",))
    body = await read_body(request, settings.max_body_bytes, settings.body_timeout_s)
    frames, sid, _ = await run_in_threadpool(decode_upload, body, mt, request.headers.get("content-type", ""), settings)
    del body
    lock = service.upload_lock(sid)
    try:
        # Concurrent uploads of one scene: the first creates it (201), the others then find it (200).
        # (With several HTTP workers this holds within each process; two processes that receive the
        # same new scene at the same moment may both answer 201.)
        async with lock:
            existed = await run_in_threadpool(service.summary, sid) is not None
            prepared = False
            if not service.executor.has_scene(sid):
                if service.shared:
                    # Resident before it is stored: holds() must not take it for deleted meanwhile.
                    service.unsaved.add(sid)
                try:
                    await service.executor.submit(PrepareJob(sid, frames, time.monotonic() + settings.request_timeout_s))
                    prepared = True
                except ApiError as e:
                    # A stored scene exists whether or not a worker holds it (its first clip prepares
                    # it). With pipeline workers this upload stored it before its preparation, and
                    # another HTTP process may have answered 200 on seeing the file meanwhile.
                    if e.status not in _PASSING or service.store is None \
                            or not await run_in_threadpool(service.store.exists, sid):
                        raise
                    log.warning("scene %s is stored, but preparing it failed (%s: %s); its first clip prepares it",
                                sid, e.code, e.message)
            # (An executor whose residency is the store wrote the file before preparing it.)
            if service.store is not None and not (prepared and service.executor.residency_is_storage):
                try:
                    # Also when the file is there: a truncated or corrupt one is written again.
                    await run_in_threadpool(service.store.ensure, sid, frames)
                except OSError as e:
                    if prepared:
                        # Not kept in memory either: the upload failed, so the scene must not be served.
                        service.executor.drop_scene(sid)
                    log.error("could not store scene %s: %s", sid, e)
                    raise ApiError(507, f"could not store the scene: {e.strerror or e}", None,
                                   code="insufficient_storage") from None
            summary = await run_in_threadpool(service.summary, sid)
    finally:
        service.unsaved.discard(sid)
        service.release_upload_lock(sid, lock)
    if summary is None:  # evicted and not stored between the two steps: say what happened
        raise ApiError(503, "the scene was evicted right after its upload; retry", None, code="evicted",
                       headers={"Retry-After": str(settings.retry_after_s)})
    return JSONResponse(summary, status_code=200 if existed else 201, headers={"Location": f"/v1/scenes/{sid}"})


@router.get("/{scene_id}", summary="Scene summary (sizes, resident on the device, stored on disk)",
            responses={404: {"description": "unknown scene"}, **ERROR_RESPONSES})
async def get_scene(scene_id: str, service: Service = Depends(get_service)) -> JSONResponse:
    check_scene_id(scene_id)
    summary = await run_in_threadpool(service.summary, scene_id)
    if summary is None:
        raise ApiError(404, f"unknown scene {scene_id}", "scene_id", code="scene_not_found")
    elsewhere = await service.executor.residency(scene_id)
    if elsewhere is not None:  # the pipeline workers hold the scenes
        summary["resident"], summary["device_bytes"] = elsewhere
    return JSONResponse(summary)


@router.delete("/{scene_id}", status_code=204, summary="Evict the scene and delete it from the store",
               responses={404: {"description": "unknown scene"}, **ERROR_RESPONSES})
async def delete_scene(scene_id: str, service: Service = Depends(get_service)) -> Response:
    """With several HTTP worker processes: the file is removed from the shared store and the copy of
    the answering process is dropped; every other process drops its resident copy on its next access
    to the scene (it finds the file gone), so each answers 404 from the moment this answers 204."""
    check_scene_id(scene_id)
    deleted = False
    if service.store is not None:
        try:
            deleted = await run_in_threadpool(service.store.delete, scene_id)
        except OSError as e:  # (a read-only or failing store): nothing changed, the resident copy stays
            log.error("could not delete stored scene %s: %s", scene_id, e)
            raise StoreUnavailable(e, service.settings.retry_after_s) from None
    # The file first, then the resident copies: a clip job that prepares the scene meanwhile from
    # frames read before the file went is dropped here, or finds the file gone once it has cached
    # the scene (ThreadExecutor, is_stored), so the scene does not come back after the 204.
    dropped = service.executor.drop_scene(scene_id)
    # A copy resident here without its file was deleted already, by another process.
    known = deleted or (dropped and not service.stale(scene_id, deleted))
    if not known:
        raise ApiError(404, f"unknown scene {scene_id}", "scene_id", code="scene_not_found")
    return Response(status_code=204)
