"""The service's error responses: ``{"error": {"code", "message", "field"}}`` for every failure.

Status codes: 400 malformed (not JSON, not safetensors, undecodable image, bad scene id), 401
missing or wrong token, 404 unknown scene or route, 405 method, 406 unsupported Accept, 408 a body
that stopped arriving, 413 body over the limit, 415 wrong content type, 422 invalid values, 429
queue full, 503 draining, not ready or the scene store unavailable (all with Retry-After), 504
deadline passed while queued, 507 the scene store is full, 500 only for server faults.
(Requests that are not HTTP, headers that do not arrive in time and connections over the cap are
answered in the same shape before the app, by :mod:`puzzles_warp.server.connections`.)
"""

from __future__ import annotations

import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from puzzles_warp.errors import InputError

log = logging.getLogger("puzzles_warp.server")

_CODES = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    406: "not_acceptable",
    408: "request_timeout",
    411: "length_required",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "invalid_value",
    429: "queue_full",
    500: "internal",
    503: "unavailable",
    504: "deadline_exceeded",
    507: "insufficient_storage",
}


class ApiError(Exception):
    """An error answered to the client as JSON.

    Args:
        status: HTTP status.
        message: human-readable explanation.
        field: the offending input (``"params.num_views"``, ``"frames[1].K"``, ``"body"``), if any.
        code: machine-readable code; defaults to one per status.
        headers: extra response headers (``Retry-After``, ``WWW-Authenticate``).
    """

    def __init__(self, status: int, message: str, field: str | None = None, *, code: str | None = None,
                 headers: dict[str, str] | None = None):
        super().__init__(message)
        self.status = status
        self.message = message
        self.field = field
        self.code = code or _CODES.get(status, "error")
        self.headers = headers or {}


class QueueFull(ApiError):
    def __init__(self, retry_after: int):
        super().__init__(429, "the job queue is full; retry later", code="queue_full",
                         headers={"Retry-After": str(retry_after)})


class Draining(ApiError):
    def __init__(self, retry_after: int):
        super().__init__(503, "the server is shutting down; retry against a fresh instance", code="draining",
                         headers={"Retry-After": str(retry_after)})


class StoreUnavailable(ApiError):
    """The scene store could not be read or changed (a read-only, unreadable or failing disk).

    Nothing was changed: a DELETE that cannot remove the file keeps the resident copy too. The
    store may come back (a remount, a repaired disk), so the client is told to retry.
    """

    def __init__(self, e: OSError, retry_after: int):
        super().__init__(503, f"the scene store is unavailable ({e.strerror or e}); retry", None,
                         code="store_unavailable", headers={"Retry-After": str(retry_after)})


class DeadlineExceeded(ApiError):
    def __init__(self, waited_s: float):
        super().__init__(504, f"the request's deadline passed after {waited_s:.3f} s in the queue; it was not computed",
                         code="deadline_exceeded")


class SceneNotFound(ApiError):
    def __init__(self, scene_id: str):
        super().__init__(404, f"unknown scene {scene_id}", "scene_id", code="scene_not_found")


def from_input_error(e: InputError) -> ApiError:
    """422 for invalid values; 400 when the body itself could not be parsed (field ``body``)."""
    status = 400 if e.field == "body" else 422
    return ApiError(status, e.message, e.field, code="malformed" if status == 400 else "invalid_value")


def error_response(status: int, code: str, message: str, field: str | None = None,
                   headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message, "field": field}}, status_code=status,
                        headers=headers)


def _loc_to_field(loc: tuple[Any, ...]) -> str | None:
    # FastAPI prefixes locations with their source ("body", "path", "query", "header").
    parts = [str(p) for p in loc]
    if parts and parts[0] in ("body", "path", "query", "header", "cookie") and len(parts) > 1:
        parts = parts[1:]
    return ".".join(parts) or None


def install_handlers(app: FastAPI) -> None:
    """Make every error, FastAPI's own included, come out in the service's JSON shape."""

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc.status, exc.code, exc.message, exc.field, exc.headers)

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError) -> JSONResponse:
        e = from_input_error(exc)
        return error_response(e.status, e.code, e.message, e.field)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = exc.errors()
        first = errors[0] if errors else {"loc": (), "msg": "invalid request"}
        field = _loc_to_field(tuple(first.get("loc", ())))
        status = 400 if first.get("type") == "json_invalid" else 422
        return error_response(status, "malformed" if status == 400 else "invalid_value",
                              f"{field + ': ' if field else ''}{first.get('msg', 'invalid')}", field)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        return error_response(exc.status_code, _CODES.get(exc.status_code, "error"), message, None,
                              dict(exc.headers) if exc.headers else None)

    @app.exception_handler(Exception)
    async def _unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return error_response(500, "internal", "internal server error", None)
