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

Answers are read within a deadline (``timeout`` per attempt) and a size limit (a clip's from the
views and resolution asked for), never content-decoded: a server that trickles, or sends a clip it
was not asked for, or a compressed body that would expand, costs the caller that bound at most.
"""

from __future__ import annotations

import email.utils
import json
import math
import operator
import random
import re
import threading
import time
from typing import Any, Sequence

import httpx

from . import codec
from .errors import InputError
from .params import ClipParams
from .types import Clip, Frame

RETRY_STATUSES = (429, 503)
RETRY_ERRORS = (httpx.NetworkError, httpx.TimeoutException, httpx.RemoteProtocolError)
"""Transport errors worth another attempt: the connection failed, broke or timed out, or the
server closed it mid-answer. (A ``LocalProtocolError``, such as a header with a newline, or an
``UnsupportedProtocol`` URL would fail the same way every time.)"""

JSON_BODY_BYTES = 16 << 20
"""Largest JSON answer read (scene summaries, health: a few KB)."""
ERROR_BODY_BYTES = 64 << 10
"""Bytes of an error answer read; the rest is dropped (its message is shown cut to 500 characters)."""
CLIP_HEADER_BYTES = 100_000_000
"""Allowance for a clip body's safetensors header beyond its per-view part: the clip's metadata,
whose overlap matrix grows with the square of the scene's frames (about 9 bytes an entry: 16 MiB
at ~1,400 frames, which the server allows). This is safetensors' own limit on a header, so no
clip that decodes is refused for its size."""
VIEW_HEADER_BYTES = 64 << 10
"""Allowance for one view's metadata and tensor entries in a clip body's header (about 1 KB)."""


class ServiceError(Exception):
    """The service answered with an error.

    Attributes:
        status: HTTP status.
        code: the error's code (``"scene_not_found"``, ``"invalid_value"``, ``"queue_full"``, ...).
        message: the server's explanation.
        field: the offending input, if the server named one.
    """

    def __init__(self, status: int | str, code: str | None = None, message: str | None = None,
                 field: str | None = None):
        if code is None and isinstance(status, str):
            # Built from text alone: torch's DataLoader re-raises a worker's exception as
            # ``type(text)``, the text ending with the worker's traceback, whose last line is this
            # error's own str; without this the DataLoader gives a bare RuntimeError instead.
            text = status
            status, code, message, field = _parse_error_text(type(self).__name__, text)
            super().__init__(text)
        else:
            super().__init__(f"{status} {code}: {message}" + (f" (field {field})" if field else ""))
        self.status = status
        self.code = code
        self.message = message
        self.field = field

    def __reduce__(self):
        # Exceptions pickle as ``type(*args)``, and args holds only the message: a pickled error
        # (multiprocessing, a process pool) would not rebuild. Rebuild from the attributes.
        return type(self), (self.status, self.code, self.message, self.field)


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
        timeout: seconds an attempt may take, from connecting to the answer's last byte: past
            it, the answer is dropped (``httpx.ReadTimeout``, retried like any timeout). Each wait
            (to connect, to send, for the next bytes) is bounded by it as well, so a silent server
            is given up after ``timeout`` and one that trickles its answer within twice that.
        retries: at most this many retries after the first attempt (429, 503, :data:`RETRY_ERRORS`).
        retry_for_s: no retry starts later than this many seconds after the first attempt; when
            retries end, the last 429/503 raises :class:`Unavailable` and the last transport
            error propagates (an ``httpx.TransportError``).
        backoff_s: first backoff delay; doubled each retry (with jitter), capped by ``max_backoff_s``.
        max_backoff_s: largest delay between retries (Retry-After is honoured up to 60 s).
        transport: an httpx transport (tests).

    Raises:
        ValueError: a URL that is not ``http://`` or ``https://``, a token that is not ASCII or
            has inner whitespace or control characters, a negative (or non-integer) ``retries``, a
            ``timeout`` that is not positive, or a negative or non-finite delay.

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
        # httpx would ask for gzip and expand it unseen: a small answer could become any size.
        headers["Accept-Encoding"] = "identity"
        if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
        self.url = url.rstrip("/")
        self.retries = retries
        self.timeout = _seconds(timeout, "timeout", positive=True)
        self.retry_for_s = _seconds(retry_for_s, "retry_for_s")
        self.backoff_s = _seconds(backoff_s, "backoff_s")
        self.max_backoff_s = _seconds(max_backoff_s, "max_backoff_s")
        self._closed = threading.Event()
        self._http = httpx.Client(base_url=self.url, headers=headers, timeout=self.timeout, transport=transport,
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
        scene_id = content_id(frames)
        try:
            self.scene(scene_id)
            return scene_id
        except NotFound:
            return self._upload(codec.encode_frames(frames))

    def _upload(self, body: bytes) -> str:
        r = self._request("POST", "/v1/scenes", content=body, headers={"Content-Type": codec.FRAMES_MEDIA_TYPE})
        return r.json()["id"]

    def scene(self, scene_id: str) -> dict:
        """The scene's summary (sizes, resident, stored)."""
        return self._request("GET", f"/v1/scenes/{scene_id}").json()

    def delete_scene(self, scene_id: str) -> None:
        """Delete the scene; a retry's 404, after an attempt whose answer was lost, is success."""
        # That attempt may have deleted it: the scene is gone either way, which is what was asked.
        self._request("DELETE", f"/v1/scenes/{scene_id}", missing_ok_after_retry=True)

    # --- clips --------------------------------------------------------------------------------
    def clip(self, scene_id: str, seed: int, params: ClipParams | dict | None = None, *, depth_dtype: str = "float32",
             include_valid: bool = False, include_pts3d: bool = False, timeout_ms: float | None = None) -> Clip:
        """One clip of an uploaded scene. The same (scene, params, seed) gives the same clip.

        Raises:
            BadResponse: a success whose body is not a clip of the views and resolution asked for,
                or exceeds the size such a clip can have.
        """
        body = _clip_request(seed, params, depth_dtype, include_valid, include_pts3d)
        shape = _clip_shape(params)
        r = self._request("POST", f"/v1/scenes/{scene_id}/clips", content=body,
                          headers=_clip_headers(codec.CLIP_MEDIA_TYPE, timeout_ms),
                          max_bytes=_clip_bytes(shape, depth_dtype, include_valid, include_pts3d))
        return _clip_of(r, shape)

    def contact_sheet(self, scene_id: str, seed: int, params: ClipParams | dict | None = None) -> bytes:
        """PNG contact sheet of the clip that :meth:`clip` returns for the same arguments (a
        debugging aid: its size also grows with the scene's frames, so it is read without limit)."""
        body = _clip_request(seed, params, "float32", False, False)
        return self._request("POST", f"/v1/scenes/{scene_id}/clips", content=body,
                             headers=_clip_headers("image/png", None), max_bytes=None).content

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
        shape = _clip_shape(params)
        r = self._request("POST", "/v1/clips", files=files, headers={"Accept": codec.CLIP_MEDIA_TYPE},
                          max_bytes=_clip_bytes(shape, depth_dtype, include_valid, include_pts3d))
        return _clip_of(r, shape)

    # --- health -------------------------------------------------------------------------------
    def healthz(self) -> dict:
        return self._request("GET", "/healthz").json()

    def ready(self, timeout: float | None = None) -> bool:
        """Whether /readyz answers 200 now (no retries), waiting at most ``timeout`` seconds for
        it (default: the client's ``timeout``)."""
        wait = self.timeout if timeout is None else min(self.timeout, max(timeout, 1e-3))
        try:
            # The status is the answer: the body is not read.
            with self._http.stream("GET", "/readyz", timeout=wait) as r:
                return r.status_code == 200
        except httpx.TransportError:
            return False

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Poll /readyz until it answers 200; ``TimeoutError`` after ``timeout`` seconds (each
        poll waits at most the time left, so a server that never answers cannot stretch it)."""
        end = time.monotonic() + timeout
        while not self.ready(end - time.monotonic()):
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{_public_url(self.url)} not ready after {timeout} s")
            time.sleep(min(0.1, left))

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

    def _request(self, method: str, path: str, *, max_bytes: int | None = JSON_BODY_BYTES,
                 missing_ok_after_retry: bool = False, **kwargs: Any) -> httpx.Response:
        """The successful answer of a request, with retries.

        Args:
            method, path: the request.
            max_bytes: largest success body (``None``: no limit); beyond it, :class:`BadResponse`.
            missing_ok_after_retry: a 404 after an attempt that failed in transport (whose effect
                is unknown) is returned as success (DELETE: the lost attempt may have done it).
            kwargs: ``httpx.Client.stream`` arguments.
        """
        end = time.monotonic() + self.retry_for_s
        transport_failed = False
        for attempt in range(self.retries + 1):
            if self.closed:
                raise RuntimeError("the client was stopped")
            final = attempt == self.retries
            try:
                r = self._attempt(method, path, max_bytes, **kwargs)
            except RETRY_ERRORS:
                transport_failed = True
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
            if r.is_success or (r.status_code == 404 and missing_ok_after_retry and transport_failed):
                return r
            raise _error(r)
        raise AssertionError("unreachable")

    def _attempt(self, method: str, path: str, max_bytes: int | None, **kwargs: Any) -> httpx.Response:
        """One request, its answer read whole within ``timeout`` and ``max_bytes`` (the server's
        word, Content-Length, is not needed to stop: the body is streamed and counted)."""
        deadline = time.monotonic() + self.timeout
        with self._http.stream(method, path, **kwargs) as r:
            where = f"{method} {_public_url(r.request.url)}"
            headers = r.headers
            identity = headers.get("content-encoding", "identity").strip().lower() in ("", "identity")
            if not identity:
                if r.is_success:
                    raise BadResponse(r.status_code, "bad_response", f"{where} answered with Content-Encoding "
                                      f"{headers['content-encoding']!r}, which was not asked for")
                # An error in an encoding not asked for: left unread (decoding it could expand it).
                headers = httpx.Headers({k: v for k, v in headers.items() if k.lower() != "content-encoding"})
                return httpx.Response(r.status_code, headers=headers, request=r.request)
            if not r.is_success:
                max_bytes = ERROR_BODY_BYTES
            elif max_bytes is not None and headers.get("content-length", "").isdigit() \
                    and int(headers["content-length"]) > max_bytes:
                raise BadResponse(r.status_code, "bad_response", f"{where} announced {headers['content-length']} "
                                  f"bytes, more than the {max_bytes} its answer can need")
            chunks, size = [], 0
            for chunk in r.iter_bytes():  # (identity: the bytes as they come)
                if time.monotonic() > deadline:
                    raise httpx.ReadTimeout(f"{where}: no whole answer within {self.timeout} s", request=r.request)
                chunks.append(chunk)
                size += len(chunk)
                if max_bytes is not None and size > max_bytes:
                    if not r.is_success:
                        break  # an error's start is all its message needs
                    raise BadResponse(r.status_code, "bad_response",
                                      f"{where} sent over {max_bytes} bytes, more than its answer can need")
        return httpx.Response(r.status_code, headers=headers, content=b"".join(chunks), request=r.request)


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


def content_id(frames: Sequence[Frame]) -> str:
    """The id the server gives these frames: the hash of the frames it decodes from their upload
    body (which is what this computes, without a request)."""
    body = codec.encode_frames(frames)
    return codec.scene_id(codec.decode_frames(body, max_frames=len(frames), max_pixels=frames[0].height * frames[0].width))


def _clip_shape(params: ClipParams | dict | None) -> tuple[int, int, int] | None:
    """(views, H, W) of the clip ``params`` ask for, or None if they do not validate here (the
    server then answers why)."""
    if isinstance(params, ClipParams):
        return params.num_views, *params.resolution
    if params is not None and not isinstance(params, dict):
        return None
    # Only the two fields that size the clip: a newer server may know fields this client does not.
    try:
        p = ClipParams.parse({k: v for k, v in (params or {}).items() if k in ("num_views", "resolution")})
    except InputError:
        return None
    return p.num_views, *p.resolution


def _clip_bytes(shape: tuple[int, int, int] | None, depth_dtype: str, include_valid: bool, include_pts3d: bool) -> int:
    """Largest body a clip of ``shape`` with these options can have; for an unknown shape, what
    an explanation needs (no clip is then accepted)."""
    if shape is None:
        return ERROR_BODY_BYTES
    m, h, w = shape
    per_pixel = 3 + (2 if depth_dtype == "float16" else 4) + (1 if include_valid else 0) + (12 if include_pts3d else 0)
    return m * (h * w * per_pixel + (9 + 16) * 4 + VIEW_HEADER_BYTES) + CLIP_HEADER_BYTES


def _clip_of(r: httpx.Response, shape: tuple[int, int, int] | None) -> Clip:
    """The clip of a 200 answer, of ``shape`` (views, H, W); anything else there is the server's
    (or a proxy's) fault."""
    where = _public_url(r.request.url)
    ctype = r.headers.get("content-type", "").split(";")[0].strip().lower()
    if ctype != codec.CLIP_MEDIA_TYPE:
        raise BadResponse(r.status_code, "bad_response", f"expected a {codec.CLIP_MEDIA_TYPE} body, got "
                          f"{ctype or 'no Content-Type'} ({len(r.content)} bytes) from {where}")
    if shape is None:
        raise BadResponse(r.status_code, "bad_response", f"{where} answered a clip to params this client does "
                          "not accept (num_views or resolution)")
    m, h, w = shape
    try:
        clip = codec.decode_clip(r.content)
    except Exception as e:
        raise BadResponse(r.status_code, "bad_response", f"the clip body from {where} does not decode: {e}") from e
    got = (len(clip.views), *clip.views[0].depth.shape)
    if got != shape:
        raise BadResponse(r.status_code, "bad_response", f"{where} answered {got[0]} views of {got[1]}x{got[2]}, "
                          f"asked for {m} of {h}x{w}")
    return clip


def _public_url(url: httpx.URL | str) -> str:
    """``url`` without its userinfo (``user:password@``): fit for messages and logs."""
    url = httpx.URL(url)
    return str(url.copy_with(username=None, password=None)) if url.userinfo else str(url)


def _seconds(value: Any, name: str, positive: bool = False) -> float:
    """``value`` as a finite number of seconds, at least 0 (above 0 if ``positive``)."""
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number of seconds, got {value!r}") from None
    if isinstance(value, bool) or not math.isfinite(seconds) or seconds < 0 or (positive and seconds == 0):
        raise ValueError(f"{name} must be a finite number of seconds{' above 0' if positive else ''}, got {value!r}")
    return seconds


def _parse_error_text(name: str, text: str) -> tuple[int, str, str, str | None]:
    """(status, code, message, field) from text whose last ``<name>: ...`` is a
    :class:`ServiceError`'s str (a traceback's last line); (0, "error", text, None) if none is."""
    matches = list(re.finditer(rf"\b{re.escape(name)}: (\d{{3}}) (\S+): ", text))
    if not matches:
        return 0, "error", text, None
    found = matches[-1]
    rest = text[found.end():].rstrip()
    field = re.search(r" \(field (\S+)\)$", rest)
    if field:
        rest = rest[:field.start()]
    return int(found.group(1)), found.group(2), rest, field.group(1) if field else None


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
