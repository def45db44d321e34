"""Liveness, readiness and Prometheus metrics (not behind the token: probes and scrapers)."""

from __future__ import annotations

from dataclasses import asdict

from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from puzzles_warp import __version__

from ..app import Service, get_service
from ..errors import error_response
from ..stall import over_limit, step_limit

router = APIRouter(tags=["health"])


def _stalled(service: Service) -> JSONResponse | None:
    """503 ``stalled`` while a device worker of this process has been in one step for longer than
    its stall limit (a hung device or driver call: nothing in the process can end it)."""
    ex = service.executor
    busy, warming = ex.busy()
    limit = step_limit(service.settings, str(getattr(ex, "device", "")), warming) if busy else 0.0
    if not over_limit(busy, limit):
        return None
    what = "its warm-up" if warming else "one step of a batch"
    return error_response(503, "stalled", f"a device worker has been in {what} for {busy:.0f} s "
                          f"(limit {limit:g} s, worker_stall_s); the process needs a restart", None,
                          {"Retry-After": str(service.settings.retry_after_s)})


@router.get("/healthz", summary="Liveness: the process answers and no device worker is stuck",
            responses={503: {"description": "a device worker has been in one step of a batch beyond worker_stall_s"}})
async def healthz(service: Service = Depends(get_service)) -> JSONResponse:
    return _stalled(service) or JSONResponse({"status": "alive", "version": __version__})


@router.get("/readyz", summary="Readiness: kernels compiled, warm-up clip made, not draining",
            responses={503: {"description": "warming up, failed, no healthy device worker, stalled, or draining "
                                            "(Retry-After)"}})
async def readyz(service: Service = Depends(get_service)) -> JSONResponse:
    """With several devices: ready while at least one worker is healthy (but one stuck in a step
    makes the whole process ``stalled``); the answer lists every worker (``workers``) and the
    indices of those that are not healthy (``unhealthy``)."""
    stalled = _stalled(service)
    if stalled is not None:
        return stalled
    ex = service.executor
    workers = ex.workers()
    if ex.ready:
        body = {"status": "ready", "version": __version__, "device": str(getattr(ex, "device", ""))}
        if workers is not None:
            body["workers"] = [asdict(w) for w in workers]
            body["unhealthy"] = [w.worker for w in workers if not w.healthy]
        return JSONResponse(body)
    retry = {"Retry-After": str(service.settings.retry_after_s)}
    if ex.draining:
        return error_response(503, "draining", "the server is shutting down", None, retry)
    if ex.failure:
        return error_response(503, "warmup_failed" if workers is None else "no_healthy_worker", ex.failure, None, retry)
    return error_response(503, "not_ready", "warming up: compiling kernels and making a warm-up clip", None, retry)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics(service: Service = Depends(get_service)) -> Response:
    """With several HTTP worker processes, any child answers with the metrics of all of them (merged
    from prometheus-client's multiprocess files)."""
    return Response(service.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
