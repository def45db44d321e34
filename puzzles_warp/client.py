"""HTTP client of the puzzles-warp service (httpx, one keep-alive connection pool).

Example::

    from puzzles_warp.client import Client
    with Client("http://127.0.0.1:8000", token=None) as c:
        scene = c.upload_scene(frames)                      # content-addressed id
        clip = c.clip(scene, seed=0, params={"num_views": 8, "resolution": [224, 224]})
        views = clip.to_dust3r_views()

Requests are retried with exponential backoff (and jitter) on 429, 503, connection errors and
timeouts, waiting at least the server's Retry-After, for up to ``retry_for_s`` seconds (60: long
enough for a restarting server to come back). Retrying is safe: a clip is a pure function of
(scene, params, seed), and uploads are content-addressed. Errors that no retry can mend (a 4xx, a
malformed header, a URL without ``http://``) are raised at once.
"""

from __future__ import annotations

import email.utils
import json
import operator
import random
import threading
import time
from typing import Any, Sequence

import httpx

from . import codec
from .params import ClipParams
from .types import Clip, Frame

RETRY_STATUSES = (429, 503)
RETRY_ERRORS = (httpx.NetworkError, httpx.TimeoutException, httpx.RemoteProtocolError)
"""Transport errors worth another attempt: the connection failed, broke or timed out, or the
server closed it mid-answer. (A ``LocalProtocolError``, such as a header with a newline, or an
``UnsupportedProtocol`` URL would fail the same way every time.)"""


class ServiceError(Exception):
    """The service answered with an error.

    Attributes:
        status: HTTP status.
        code: the error's code (``"scene_not_found"``, ``"invalid_value"``, ``"queue_full"``, ...).
        message: the server's explanation.
        field: the offending input, if the server named one.
    """

    def __init__(self, status: int, code: str, message: str, field: str | None = None):
        super().__init__(f"{status} {code}: {message}" + (f" (field {field})" if field else ""))
        self.status = status
        self.code = code
        self.message = message
        self.field = field


class NotFound(ServiceError):
    """404: unknown scene (evicted from a server without a store, deleted, or never uploaded)."""


class Unavailable(ServiceError):
    """429 or 503 still answered after every retry."""


class BadResponse(ServiceError):
    """A success status whose body is not what the route answers (another service on the port, a
    proxy's page, a body cut short): ``code`` is ``"bad_response"``."""


class Client:
    """Client of one service.

    Args:
        url: base URL, e.g. ``http://127.0.0.1:8000``.
        token: bearer token, if the server requires one (surrounding whitespace, such as a secret
            file's newline, is stripped).
        timeout: seconds per HTTP request (connect, read, write).
        retries: at most this many retries after the first attempt (429, 503, :data:`RETRY_ERRORS`).
        retry_for_s: no retry starts later than this many seconds after the first attempt; when
            retries end, the last 429/503 raises :class:`Unavailable` and the last transport
            error propagates (an ``httpx.TransportError``).
        backoff_s: first backoff delay; doubled each retry (with jitter), capped by ``max_backoff_s``.
        max_backoff_s: largest delay between retries (Retry-After is honoured up to 60 s).
        transport: an httpx transport (tests).

    Raises:
        ValueError: a URL that is not ``http://`` or ``https://``, or a token that is not ASCII or
            has inner whitespace or control characters.

    :meth:`stop` (and :meth:`close`) end the retries of requests in flight in other threads: they
    raise ``RuntimeError`` instead of waiting out their backoff.
    """

    def __init__(self, url: str, token: str | None = None, *, timeout: float = 60.0, retries: int = 32,
                 retry_for_s: float = 60.0, backoff_s: float = 0.05, max_backoff_s: float = 5.0,
                 transport: httpx.BaseTransport | None = None):
        if not isinstance(url, str) or not url.lower().startswith(("http://", "https://")):
            raise ValueError(f"url must start with http:// or https://, got {url!r}")
        headers = {"User-Agent": "puzzles-warp-client"}
        token = (token or "").strip()
        if token:
            if not token.isascii() or any(c.isspace() or ord(c) < 32 or ord(c) == 127 for c in token):
                raise ValueError("token must be ASCII without whitespace or control characters")
            headers["Authorization"] = f"Bearer {token}"
        self.url = url.rstrip("/")
        self.retries = int(retries)
        self.retry_for_s = float(retry_for_s)
        self.backoff_s = float(backoff_s)
        self.max_backoff_s = float(max_backoff_s)
        self._closed = threading.Event()
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=timeout, transport=transport,
                                  limits=httpx.Limits(max_connections=64, max_keepalive_connections=64,
                                                      keepalive_expiry=30.0))
        self._jitter = random.Random()

    # --- scenes -------------------------------------------------------------------------------
    def upload_scene(self, frames: Sequence[Frame] | Frame) -> str:
        """Upload frames (once per content: repeats answer the same id) and return the scene id."""
        frames = [frames] if isinstance(frames, Frame) else list(frames)
        return self._upload(codec.encode_frames(frames))

    def ensure_scene(self, frames: Sequence[Frame] | Frame) -> str:
        """The scene id of ``frames``, uploading them only if the server does not know them."""
        frames = [frames] if isinstance(frames, Frame) else list(frames)
        body = codec.encode_frames(frames)
        # The id the server computes: the hash of the frames it decodes from this body.
        scene_id = codec.scene_id(codec.decode_frames(body, max_frames=len(frames), max_pixels=frames[0].height * frames[0].width))
        try:
            self.scene(scene_id)
            return scene_id
        except NotFound:
            return self._upload(body)

    def _upload(self, body: bytes) -> str:
        r = self._request("POST", "/v1/scenes", content=body, headers={"Content-Type": codec.FRAMES_MEDIA_TYPE})
        return r.json()["id"]

    def scene(self, scene_id: str) -> dict:
        """The scene's summary (sizes, resident, stored)."""
        return self._request("GET", f"/v1/scenes/{scene_id}").json()

    def delete_scene(self, scene_id: str) -> None:
        self._request("DELETE", f"/v1/scenes/{scene_id}")

    # --- clips --------------------------------------------------------------------------------
    def clip(self, scene_id: str, seed: int, params: ClipParams | dict | None = None, *, depth_dtype: str = "float32",
             include_valid: bool = False, include_pts3d: bool = False, timeout_ms: float | None = None) -> Clip:
        """One clip of an uploaded scene. The same (scene, params, seed) gives the same clip."""
        body = _clip_request(seed, params, depth_dtype, include_valid, include_pts3d)
        r = self._request("POST", f"/v1/scenes/{scene_id}/clips", content=body,
                          headers=_clip_headers(codec.CLIP_MEDIA_TYPE, timeout_ms))
        return _clip_of(r)

    def contact_sheet(self, scene_id: str, seed: int, params: ClipParams | dict | None = None) -> bytes:
        """PNG contact sheet of the clip that :meth:`clip` returns for the same arguments."""
        body = _clip_request(seed, params, "float32", False, False)
        return self._request("POST", f"/v1/scenes/{scene_id}/clips", content=body,
                             headers=_clip_headers("image/png", None)).content

    def augment(self, frames: Sequence[Frame] | Frame, params: ClipParams | dict | None = None, seed: int = 0, *,
                depth_dtype: str = "float32", include_valid: bool = False, include_pts3d: bool = False) -> Clip:
        """One-shot ``POST /v1/clips``: frames and request in one multipart request (nothing is kept
        on the server; use :meth:`upload_scene` and :meth:`clip` for many clips of one scene)."""
        frames = [frames] if isinstance(frames, Frame) else list(frames)
        files = {
            "frames": ("frames.safetensors", codec.encode_frames(frames), codec.FRAMES_MEDIA_TYPE),
            "request": ("request.json", _clip_request(seed, params, depth_dtype, include_valid, include_pts3d),
                        "application/json"),
        }
        r = self._request("POST", "/v1/clips", files=files, headers={"Accept": codec.CLIP_MEDIA_TYPE})
        return _clip_of(r)

    # --- health -------------------------------------------------------------------------------
    def healthz(self) -> dict:
        return self._request("GET", "/healthz").json()

    def ready(self) -> bool:
        """Whether /readyz answers 200 now (no retries)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while not self.ready():
            if time.monotonic() > end:
                raise TimeoutError(f"{self.url} not ready after {timeout} s")
            time.sleep(0.1)

    # --- plumbing -----------------------------------------------------------------------------
    def stop(self) -> None:
        """End retries: requests in flight in other threads finish their current attempt and
        raise ``RuntimeError`` instead of waiting for another; new requests raise at once. The
        connections stay open for the attempts in flight (:meth:`close` them after)."""
        self._closed.set()

    def close(self) -> None:
        """:meth:`stop`, then close the connections."""
        self._closed.set()
        self._http.close()

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def pause(self, seconds: float) -> None:
        """Sleep ``seconds``, or until :meth:`stop`; raise ``RuntimeError`` if stopped."""
        if self._closed.wait(max(seconds, 0.0)):
            raise RuntimeError("the client was stopped")

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _delay(self, attempt: int) -> float:
        return min(self.max_backoff_s, self.backoff_s * (2 ** attempt)) * (0.5 + 0.5 * self._jitter.random())

    def _request(self, method: str, path: str, **kwargs: Any) -> httpx.Response:
        end = time.monotonic() + self.retry_for_s
        for attempt in range(self.retries + 1):
            if self.closed:
                raise RuntimeError("the client was stopped")
            final = attempt == self.retries
            try:
                r = self._http.request(method, path, **kwargs)
            except RETRY_ERRORS:
                delay = self._delay(attempt)
                if final or self.closed or time.monotonic() + delay > end:
                    raise
                self.pause(delay)
                continue
            if r.status_code in RETRY_STATUSES and not final:
                delay = max(self._delay(attempt), _retry_after(r))
                if time.monotonic() + delay <= end:
                    self.pause(delay)
                    continue
            if r.is_success:
                return r
            raise _error(r)
        raise AssertionError("unreachable")


def _clip_request(seed: int, params: ClipParams | dict | None, depth_dtype: str, include_valid: bool,
                  include_pts3d: bool) -> bytes:
    if isinstance(params, ClipParams):
        params = params.model_dump(mode="json")
    if isinstance(seed, bool):
        raise TypeError("seed must be an integer, got bool")
    doc = {"seed": operator.index(seed), "params": params, "depth_dtype": depth_dtype, "include_valid": include_valid,
           "include_pts3d": include_pts3d}
    return json.dumps(doc, separators=(",", ":")).encode()


def _clip_headers(accept: str, timeout_ms: float | None) -> dict[str, str]:
    h = {"Content-Type": "application/json", "Accept": accept}
    if timeout_ms is not None:
        h["X-Request-Timeout-Ms"] = str(timeout_ms)
    return h


def _clip_of(r: httpx.Response) -> Clip:
    """The clip of a 200 answer; anything else there is the server's (or a proxy's) fault."""
    ctype = r.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != codec.CLIP_MEDIA_TYPE:
        raise BadResponse(r.status_code, "bad_response", f"expected a {codec.CLIP_MEDIA_TYPE} body, got "
                          f"{ctype or 'no Content-Type'} ({len(r.content)} bytes) from {r.request.url}")
    try:
        return codec.decode_clip(r.content)
    except Exception as e:
        raise BadResponse(r.status_code, "bad_response", f"the clip body from {r.request.url} does not decode: {e}") from e


def _retry_after(r: httpx.Response) -> float:
    """Seconds of a Retry-After header (delta-seconds or HTTP date), capped at 60; 0 if absent."""
    value = r.headers.get("retry-after")
    if not value:
        return 0.0
    try:
        seconds = float(value)
    except ValueError:
        try:
            when = email.utils.parsedate_to_datetime(value)
        except (TypeError, ValueError):
            return 0.0
        seconds = when.timestamp() - time.time()
    return min(max(seconds, 0.0), 60.0)


def _error(r: httpx.Response) -> ServiceError:
    code, message, field = "error", r.text[:500], None
    try:
        err = r.json()["error"]
        code, message, field = err.get("code", code), err.get("message", message), err.get("field")
    except (ValueError, KeyError, TypeError, AttributeError):
        pass
    cls = NotFound if r.status_code == 404 else Unavailable if r.status_code in RETRY_STATUSES else ServiceError
    return cls(r.status_code, code, message, field)
