"""``puzzles-warp serve`` / ``python -m puzzles_warp.server``: settings, then uvicorn.

Every :class:`~puzzles_warp.server.settings.Settings` field is a command-line option
(``max_body_bytes`` -> ``--max-body-bytes``) and an environment variable
(``PUZZLES_WARP_MAX_BODY_BYTES``); the command line wins. SIGTERM (or Ctrl+C) drains: new requests
get 503 with Retry-After, /readyz turns 503, requests in flight complete (up to
``drain_timeout_s``; those still running then are answered 503 ``draining`` too, by
:class:`~puzzles_warp.server.app.DrainCutoffMiddleware`), then every worker finishes its queue and
the process exits.

With ``--http-workers N`` (N > 1) this process becomes the supervisor of N such servers
(:mod:`puzzles_warp.server.supervisor`); with 1 (the default) it is the server itself.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import math
import sys
from typing import Callable, Sequence

import uvicorn
from pydantic import ValidationError

from .connections import guarded_protocol, raise_open_file_limit
from .settings import Settings

log = logging.getLogger("puzzles_warp.server")


class DrainingServer(uvicorn.Server):
    """uvicorn's server, telling the executor to refuse new work the moment a signal arrives.

    uvicorn then stops accepting connections and waits for the open ones; the app's lifespan
    shutdown finally drains the worker's queue.
    """

    def __init__(self, config: uvicorn.Config, on_drain: Callable[[], None]):
        super().__init__(config)
        self._on_drain = on_drain

    def handle_exit(self, sig, frame) -> None:
        self._on_drain()  # signal-safe: it only sets a flag
        super().handle_exit(sig, frame)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def build_parser() -> argparse.ArgumentParser:
    """Options generated from the Settings fields (one source of truth), plus ``--warmup-only``."""
    p = argparse.ArgumentParser(
        prog="puzzles-warp serve",
        description="Run the puzzles-warp augmentation service (FastAPI on uvicorn). Every option can also be "
                    "set in the environment as PUZZLES_WARP_<OPTION>.",
    )
    for name, f in Settings.model_fields.items():
        default = f.default
        if name == "token":
            default = "unset"
        help_text = f"{f.description or ''} (env PUZZLES_WARP_{name.upper()}; default: {default})"
        help_text = help_text.replace("%", "%%")
        if f.annotation is bool:
            p.add_argument(_flag(name), dest=name, action=argparse.BooleanOptionalAction, default=None, help=help_text)
        else:
            p.add_argument(_flag(name), dest=name, default=None, metavar=name.upper(), help=help_text)
    p.add_argument("--warmup-only", action="store_true",
                   help="compile the Warp kernels on the device and make a warm-up clip, then exit "
                        "(fills the kernel cache, e.g. when building an image)")
    return p


def load_settings(argv: Sequence[str] | None = None) -> tuple[Settings, argparse.Namespace]:
    args = build_parser().parse_args(argv)
    overrides = {k: v for k, v in vars(args).items() if k in Settings.model_fields and v is not None}
    return Settings(**overrides), args


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def configure_logging(settings: Settings) -> None:
    level = getattr(logging, settings.log_level.upper())
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logging.getLogger("puzzles_warp").setLevel(level)


def uvicorn_config(app, settings: Settings, on_refuse: Callable[[str], None] | None = None) -> uvicorn.Config:
    """uvicorn's configuration of one server process (alone, or one HTTP worker child);
    ``on_refuse`` counts the connection guards' answers (:mod:`puzzles_warp.server.connections`)."""
    return uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=settings.log_level,
        access_log=settings.access_log,
        timeout_keep_alive=settings.timeout_keep_alive_s,
        timeout_graceful_shutdown=int(math.ceil(settings.drain_timeout_s)),
        lifespan="on",
        http=guarded_protocol(settings.header_timeout_s, settings.max_header_bytes, settings.max_connections,
                              settings.retry_after_s, on_refuse),
    )


def main(argv: Sequence[str] | None = None) -> int:
    """Parse settings and serve until SIGTERM/SIGINT. Returns the exit status."""
    try:
        settings, args = load_settings(argv)
    except ValidationError as e:
        lines = [f"  {_flag(str(err['loc'][0])) if err.get('loc') else ''}: {err['msg']}" for err in e.errors()]
        print("puzzles-warp serve: invalid settings\n" + "\n".join(lines), file=sys.stderr)
        return 2
    configure_logging(settings)

    if args.warmup_only:
        import time

        from puzzles_warp import Augmentor

        from .executor import warmup

        # Each distinct device once (cpu,cpu warms the CPU once).
        for device in dict.fromkeys(settings.resolved_devices()):
            aug = Augmentor(device)
            t0 = time.perf_counter()
            warmup(aug)
            print(f"warm-up on {aug.device} done in {time.perf_counter() - t0:.2f} s")
        return 0

    if not _is_loopback(settings.host):
        log.warning("binding %s, which is not a loopback address%s", settings.host,
                    "" if settings.token else "; no token is set, so anyone who can reach it may use it")

    if settings.supervised:
        from .procname import name_process
        from .supervisor import serve

        name_process("super")  # (here, not in serve: a test calling serve keeps its own name)
        return serve(settings)

    server = build_server(settings)
    if server is None:
        return 2
    server.run()
    return 0 if server.started else 1


def build_server(settings: Settings, executor=None) -> DrainingServer | None:
    """One serving process's server: its process settings (Python's switch interval, the CPU
    launch threads: not create_app's, since an app embedded elsewhere keeps its host's), the app,
    and uvicorn draining the app's executor on a signal. None, after saying why on stderr, for
    settings only the device list can judge (``fail_worker``)."""
    from .app import create_app

    sys.setswitchinterval(settings.switch_interval_ms / 1000.0)
    raise_open_file_limit(settings.max_connections)
    if executor is None:  # an HTTP process of a pipeline pool runs no kernels itself
        from puzzles_warp import kernels

        kernels.set_cpu_threads(settings.resolved_cpu_threads())
    try:
        app = create_app(settings, executor=executor, freeze_heap=settings.gc_freeze)
    except ValueError as e:
        print(f"puzzles-warp serve: invalid settings\n  {e}", file=sys.stderr)
        return None
    config = uvicorn_config(app, settings, on_refuse=app.state.service.metrics.connection_refused)
    return DrainingServer(config, on_drain=app.state.service.executor.begin_drain)


if __name__ == "__main__":
    sys.exit(main())
