"""Bounded load generator for the puzzles-warp service (loopback only).

Uploads a sample scene, then for each concurrency level runs that many keep-alive workers (one
connection each) sending ``POST /v1/scenes/{id}/clips`` with distinct seeds for a fixed duration,
and reports clips/s, body throughput, p50/p95/p99 latency, errors and the server's mean batch size
per level, the means of the server's own stages (queue wait, compute, encode: its ``Server-Timing``
header), and how many server processes answered (``X-Worker-Pid``; with ``--http-workers`` each
connection stays with the child that accepted it), and the garbage collector's pauses in the serving
processes (``gc ms/s``: ms of pause a second; ``full gcs``: full collections and their mean pause), as one
markdown table (also what ``--results`` appends). Connections are the minimal keep-alive client of
``rawhttp.py`` (``--client raw``, the default), so that reading the bodies costs the generator
little, or httpx (``--client httpx``), the library of the trainers' ``Client``.

    python benchmarks/loadtest.py --spawn                      # start a server, sweep, stop it
    python benchmarks/loadtest.py --url http://127.0.0.1:8000  # a running server
    python benchmarks/loadtest.py --spawn --views 8 --resolution 224 224 --frame-size 480 640 --json out.json
    python benchmarks/loadtest.py --spawn --http-workers 4       # a server of 4 HTTP worker processes
    python benchmarks/loadtest.py --spawn --http-workers 8 --client-procs 8   # and 8 load processes
    python benchmarks/loadtest.py --spawn --http-workers 8 --pipeline-workers 4   # 4 shared pipeline processes

Only loopback URLs are accepted: this tool generates load, and must not be pointed at anything
but the machine it runs on. Every level is bounded in time (``--duration``) and in requests
(``--max-requests``).
"""

from __future__ import annotations

import argparse
import asyncio
import ipaddress
import itertools
import json
import os
import socket
import sys
import time
from collections import Counter
from pathlib import Path
from urllib.parse import urlsplit

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))
import rawhttp  # noqa: E402  (beside this script)
from common import add_results_option, append_results  # noqa: E402


def is_loopback_url(url: str) -> bool:
    """True only for http(s) URLs whose host is, and resolves only to, loopback addresses."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        return False
    host = parts.hostname
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        pass
    if host != "localhost":
        return False
    try:
        infos = socket.getaddrinfo(host, parts.port or 80, proto=socket.IPPROTO_TCP)
    except socket.gaierror:
        return False
    return bool(infos) and all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


def percentile(sorted_values: list[float], q: float) -> float | None:
    """Nearest-rank percentile (q in [0, 100]) of an ascending list; None when empty."""
    if not sorted_values:
        return None
    rank = max(1, int(-(-q * len(sorted_values) // 100)))
    return sorted_values[min(rank, len(sorted_values)) - 1]


_TOTALS = {
    "puzzles_warp_batch_size_sum": "batch_sum",
    "puzzles_warp_batch_size_count": "batches",
    'puzzles_warp_gc_pause_seconds_sum{generation="0"}': "gc0_s",
    'puzzles_warp_gc_pause_seconds_sum{generation="1"}': "gc1_s",
    'puzzles_warp_gc_pause_seconds_sum{generation="2"}': "gc2_s",
    'puzzles_warp_gc_pause_seconds_count{generation="2"}': "gc2",
}


def _server_totals(metrics_text: str) -> dict[str, float]:
    """The server's running totals that a level reports the growth of: clips and batches, and the
    garbage collector's pauses (summed over the serving processes)."""
    out = dict.fromkeys(_TOTALS.values(), 0.0)
    for line in metrics_text.splitlines():
        name, _, value = line.rpartition(" ")
        if name in _TOTALS:
            out[_TOTALS[name]] = float(value)
    return out


class _Httpx:
    """Requests through a shared ``httpx.AsyncClient`` (``--client httpx``)."""

    errors = (httpx.HTTPError,)

    def __init__(self, client: httpx.AsyncClient):
        self.client = client

    async def post(self, path: str, content: bytes) -> tuple[int, dict, int]:
        r = await self.client.post(path, content=content)
        return r.status_code, r.headers, len(r.content)

    async def close(self) -> None:
        pass


class _Raw:
    """Requests on one own keep-alive connection (``--client raw``, see ``rawhttp.py``)."""

    errors = (OSError, asyncio.IncompleteReadError, asyncio.TimeoutError, rawhttp.HTTPProtocolError)

    def __init__(self, url: str, headers: dict, timeout: float):
        self.conn = rawhttp.RawConnection(url, headers, timeout)

    async def post(self, path: str, content: bytes) -> tuple[int, dict, int]:
        status, headers, body = await self.conn.request("POST", path, content)
        return status, headers, len(body)

    async def close(self) -> None:
        await self.conn.close()


async def _requesters(kind: str, client: httpx.AsyncClient | None, url: str, headers: dict, timeout: float,
                      concurrency: int) -> list:
    """``concurrency`` requesters with their connections open (so that a level measures requests)."""
    if kind == "httpx":
        assert client is not None
        await asyncio.gather(*(client.get("/healthz") for _ in range(concurrency)))
        return [_Httpx(client)] * concurrency
    raws = [_Raw(url, headers, timeout) for _ in range(concurrency)]
    await asyncio.gather(*(r.conn.open() for r in raws))
    return raws


def _server_timing(value: str | None) -> dict[str, float]:
    """``{"queue": ms, "compute": ms, "encode": ms}`` from a ``Server-Timing`` header."""
    out = {}
    for item in (value or "").split(","):
        name, _, rest = item.strip().partition(";")
        if rest.startswith("dur="):
            try:
                out[name] = float(rest[4:])
            except ValueError:
                pass
    return out


async def _drive(requesters: list, path: str, fields: dict, duration: float, max_requests: int, seeds) -> dict:
    """Run one worker per requester for ``duration`` seconds; raw results."""
    latencies: list[float] = []
    errors: Counter = Counter()
    pids: set[str] = set()
    timing: dict[str, float] = {}
    sent = 0
    nbytes = 0
    loop = asyncio.get_running_loop()
    end = loop.time() + duration

    async def worker(req) -> None:
        nonlocal sent, nbytes
        while loop.time() < end and sent < max_requests:
            sent += 1
            content = clip_body(next(seeds), fields)
            t0 = time.perf_counter()
            try:
                status, headers, n = await req.post(path, content)
            except req.errors as e:
                errors[type(e).__name__] += 1
                continue
            dt = time.perf_counter() - t0
            if status == 200:
                latencies.append(dt)
                nbytes += n
                pid = headers.get("x-worker-pid")
                if pid is not None:
                    pids.add(pid)
                for k, v in _server_timing(headers.get("server-timing")).items():
                    timing[k] = timing.get(k, 0.0) + v
            else:
                errors[str(status)] += 1

    cpu0 = time.process_time()
    await asyncio.gather(*(worker(r) for r in requesters))
    return {"latencies": latencies, "errors": dict(errors), "pids": sorted(pids), "sent": sent, "bytes": nbytes,
            "timing": timing, "cpu_s": time.process_time() - cpu0}


def host_cpu() -> tuple[int, int] | None:
    """(busy, total) clock ticks of all CPUs so far, from /proc/stat (None where there is none)."""
    try:
        with open("/proc/stat") as f:
            ticks = [int(x) for x in f.readline().split()[1:9]]  # user .. steal (guest is in user already)
    except (OSError, ValueError):
        return None
    return sum(ticks) - ticks[3] - ticks[4], sum(ticks)  # less idle and iowait


def busy_cores(before: tuple[int, int] | None, after: tuple[int, int] | None) -> float | None:
    """Cores the whole host kept busy between two :func:`host_cpu` readings."""
    if before is None or after is None or after[1] <= before[1]:
        return None
    return (after[0] - before[0]) / (after[1] - before[1]) * (os.cpu_count() or 1)


def role_cpu(root: int | None = None) -> dict[str, dict[int, float]]:
    """CPU seconds so far of the server's processes by role and pid (roles ``http``, ``pipe``:
    the names of ``puzzles_warp.server.procname``, ``puzzles-http-N`` and ``puzzles-pipe-N``),
    from ``/proc/<pid>/stat``: the processes below ``root`` (the spawned server), or with no root
    every process so named on the host. Empty where there is no ``/proc``."""
    tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    try:
        pids = [int(d) for d in os.listdir("/proc") if d.isdigit()]
    except OSError:
        return {}
    stats, children = {}, {}
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                text = f.read()
        except OSError:  # (gone meanwhile)
            continue
        comm = text[text.find("(") + 1:text.rfind(")")]
        fields = text[text.rfind(")") + 2:].split()
        children.setdefault(int(fields[1]), []).append(pid)
        stats[pid] = (comm, (int(fields[11]) + int(fields[12])) / tick)  # utime, stime
    if root is not None:
        keep, todo = set(), [root]
        while todo:
            for c in children.get(todo.pop(), []):
                keep.add(c)
                todo.append(c)
    else:
        keep = set(stats)
    out: dict[str, dict[int, float]] = {}
    for pid in keep & set(stats):
        comm, cpu = stats[pid]
        if comm.startswith("puzzles-"):
            out.setdefault(comm[len("puzzles-"):].split("-")[0], {})[pid] = cpu
    return out


def role_cores(before: dict[str, dict[int, float]], after: dict[str, dict[int, float]], role: str,
               elapsed: float) -> float | None:
    """Cores ``role``'s processes used between two :func:`role_cpu` readings; None when there are
    none, or when the set of processes changed meanwhile (one restarted: its figure would be off)."""
    b, a = before.get(role), after.get(role)
    if not a or not b or set(a) != set(b) or elapsed <= 0:
        return None
    return round((sum(a.values()) - sum(b.values())) / elapsed, 2)


def clip_body(seed: int, fields: dict) -> bytes:
    """JSON body of one clip request: the seed and the level's fixed fields (params, depth dtype)."""
    return json.dumps({"seed": seed, **fields}, separators=(",", ":")).encode()


def _client_process(kind: str, url: str, headers: dict, timeout: float, path: str, fields: dict, concurrency: int,
                    duration: float, max_requests: int, first_seed: int, start, ready, result) -> None:
    """One load-generating process (``--client-procs``): its own event loop and connections."""

    async def go() -> dict:
        limits = httpx.Limits(max_connections=concurrency, max_keepalive_connections=concurrency)
        async with httpx.AsyncClient(base_url=url, headers=headers, limits=limits, timeout=timeout) as client:
            reqs = await _requesters(kind, client, url, headers, timeout, concurrency)
            ready.put(first_seed)
            await asyncio.get_running_loop().run_in_executor(None, start.wait)
            try:
                return await _drive(reqs, path, fields, duration, max_requests, itertools.count(first_seed))
            finally:
                await asyncio.gather(*(r.close() for r in reqs))

    result.put(rawhttp.run(go()))


async def run_level(client: httpx.AsyncClient, path: str, fields: dict, concurrency: int, duration: float,
                    max_requests: int, seeds, *, procs: int = 1, url: str = "", headers: dict | None = None,
                    timeout: float = 30.0, kind: str = "raw", root: int | None = None) -> dict:
    """One concurrency level; ``fields`` are every request's fixed fields (see :func:`clip_body`);
    ``root``: the spawned server's pid (its processes' cores are reported by role)."""
    before = _server_totals((await client.get("/metrics")).text)
    t0 = time.perf_counter()
    cpu_before = host_cpu()
    roles_before = role_cpu(root)
    if procs <= 1:
        reqs = await _requesters(kind, client, url, headers or {}, timeout, concurrency)
        t0 = time.perf_counter()
        try:
            raws = [await _drive(reqs, path, fields, duration, max_requests, seeds)]
        finally:
            elapsed = time.perf_counter() - t0
            await asyncio.gather(*(r.close() for r in reqs))
    else:
        import multiprocessing as mp

        from children import collect  # beside this script (run as one, its folder is on sys.path)

        ctx = mp.get_context("spawn")
        start, ready, result = ctx.Event(), ctx.Queue(), ctx.Queue()
        shares = [concurrency // procs + (i < concurrency % procs) for i in range(procs)]
        base = next(seeds) * 1_000_000_000  # distinct from every other level's seeds
        children = [
            ctx.Process(target=_client_process, args=(kind, url, headers or {}, timeout, path, fields, n, duration,
                                                      max(1, max_requests // procs), base + i * 10_000_000, start, ready, result))
            for i, n in enumerate(shares) if n
        ]
        for ch in children:
            ch.start()
        loop = asyncio.get_running_loop()
        try:
            # Every child has started and opened its connections before the level's clock starts.
            await loop.run_in_executor(None, collect, ready, children, 120)
            t0 = time.perf_counter()
            cpu_before = host_cpu()
            roles_before = role_cpu(root)
            start.set()
            raws = await loop.run_in_executor(None, collect, result, children, duration + timeout + 120)
            elapsed = time.perf_counter() - t0
        finally:
            for ch in children:
                ch.join(timeout=30 if start.is_set() else 0)
                if ch.is_alive():
                    ch.terminate()
    cpu_after = host_cpu()
    roles_after = role_cpu(root)
    after = _server_totals((await client.get("/metrics")).text)
    latencies = sorted(x for r in raws for x in r["latencies"])
    errors: Counter = Counter()
    for r in raws:
        errors.update(r["errors"])
    pids = {p for r in raws for p in r["pids"]}
    nbytes = sum(r["bytes"] for r in raws)
    sent = sum(r["sent"] for r in raws)
    ms = lambda v: None if v is None else round(v * 1e3, 2)
    grew = {k: after[k] - before[k] for k in after}
    batches = grew["batches"]
    timing: Counter = Counter()
    for r in raws:
        timing.update(r["timing"])
    ok = len(latencies)
    return {
        "concurrency": concurrency,
        "client_procs": procs,
        "seconds": round(elapsed, 3),
        "requests": sent,
        "ok": len(latencies),
        "errors": dict(errors),
        "clips_per_s": round(len(latencies) / elapsed, 1) if elapsed > 0 else 0.0,
        "mb_per_s": round(nbytes / elapsed / 1e6, 2) if elapsed > 0 else 0.0,
        "p50_ms": ms(percentile(latencies, 50)),
        "p95_ms": ms(percentile(latencies, 95)),
        "p99_ms": ms(percentile(latencies, 99)),
        "mean_batch": round(grew["batch_sum"] / batches, 2) if batches else None,
        # The collector's pauses in every serving process: ms of pause a second of the level, and the
        # full collections (each stops its whole process: every request it holds waits). Several
        # processes record theirs every 0.5 s, so a pause near a level's end may count in the next.
        "gc_ms_per_s": round((grew["gc0_s"] + grew["gc1_s"] + grew["gc2_s"]) * 1e3 / elapsed, 2) if elapsed > 0 else None,
        "gc_full": int(grew["gc2"]),
        "gc_full_mean_ms": round(grew["gc2_s"] * 1e3 / grew["gc2"], 1) if grew["gc2"] else None,
        "processes": len(pids) or None,
        # Means over the level's answers of the server's own stages (its Server-Timing header).
        **{f"server_{k}_ms": round(timing[k] / ok, 2) if ok and k in timing else None for k in ("queue", "compute", "encode", "link", "app")},
        # Where the host's cores went: all of them, and the load generator's share (the rest is the
        # server and the kernel's loopback work; on one host they compete for the same cores).
        "host_busy_cores": None if (b := busy_cores(cpu_before, cpu_after)) is None else round(b, 2),
        "client_cores": round(sum(r["cpu_s"] for r in raws) / elapsed, 2) if elapsed > 0 else None,
        # The server's share, by role (its processes' names; see role_cpu).
        **{f"{role}_cores": role_cores(roles_before, roles_after, role, elapsed) for role in ("http", "pipe")},
        "client": kind,
    }


async def sweep(url: str, args: argparse.Namespace) -> dict:
    from puzzles_warp import codec
    from puzzles_warp.samples import sample_frames

    headers = {"Content-Type": "application/json", "Accept": codec.CLIP_MEDIA_TYPE}
    if args.token:
        headers["Authorization"] = f"Bearer {args.token}"
    top = max(args.levels)
    limits = httpx.Limits(max_connections=top, max_keepalive_connections=top)
    async with httpx.AsyncClient(base_url=url, headers=headers, limits=limits, timeout=args.timeout) as client:
        ready = await client.get("/readyz")
        if ready.status_code != 200:
            raise SystemExit(f"{url} is not ready: {ready.status_code} {ready.text[:200]}")
        frames = sample_frames(args.frames, args.frame_size[0], args.frame_size[1])
        up = await client.post("/v1/scenes", content=codec.encode_frames(frames),
                               headers={**headers, "Content-Type": codec.FRAMES_MEDIA_TYPE})
        if up.status_code not in (200, 201):
            raise SystemExit(f"upload failed: {up.status_code} {up.text[:300]}")
        scene = up.json()
        params = {"num_views": args.views, "resolution": list(args.resolution)}
        extra = {"depth_dtype": args.depth_dtype}
        path = f"/v1/scenes/{scene['id']}/clips"

        fields = {"params": params, **extra}
        probe = await client.post(path, content=clip_body(0, fields))
        if probe.status_code != 200:
            raise SystemExit(f"clip request failed: {probe.status_code} {probe.text[:300]}")
        seeds = itertools.count(1)
        if args.warmup > 0:  # unmeasured: the server's first seconds (scenes reaching each worker, models fitted)
            c = args.levels[0]
            await run_level(client, path, fields, c, args.warmup, args.max_requests, seeds, procs=min(args.client_procs, c),
                            url=url, headers=headers, timeout=args.timeout, kind=args.client,
                            root=getattr(args, "server_pid", None))
        levels = []
        for c in args.levels:
            procs = min(args.client_procs, c)
            levels.append(await run_level(client, path, fields, c, args.duration, args.max_requests, seeds, procs=procs,
                                          url=url, headers=headers, timeout=args.timeout, kind=args.client,
                                          root=getattr(args, "server_pid", None)))
            if not args.quiet:
                print(_row(levels[-1]), flush=True) if len(levels) > 1 else print(_header() + "\n" + _row(levels[-1]), flush=True)
        return {"url": url, "device": ready.json().get("device"), "http_workers": args.http_workers,
                "pipeline_workers": args.pipeline_workers, "client": args.client,
                "scene": scene, "params": params, **extra,
                "duration_s": args.duration, "warmup_s": args.warmup, "body_bytes": len(probe.content), "levels": levels}


def _f2(v) -> str:
    return "-" if v is None else f"{v:.2f}"


def _full(r: dict) -> str:
    """Full collections of the level, and their mean pause: ``2x31ms``."""
    n = r.get("gc_full")
    return "-" if n is None else f"{n}x{r['gc_full_mean_ms']:.0f}ms" if n else "0"


_COLUMNS = (  # (title, the cell of one level's result): the printed table and --results alike
    ("conc", lambda r: str(r["concurrency"])),
    ("clips/s", lambda r: f"{r['clips_per_s']:.1f}"),
    ("MB/s", lambda r: f"{r['mb_per_s']:.2f}"),
    ("p50 ms", lambda r: _f2(r["p50_ms"])),
    ("p95 ms", lambda r: _f2(r["p95_ms"])),
    ("p99 ms", lambda r: _f2(r["p99_ms"])),
    ("batch", lambda r: _f2(r["mean_batch"])),
    ("procs", lambda r: str(r["processes"] or "-")),
    ("queue ms", lambda r: _f2(r["server_queue_ms"])),
    ("compute ms", lambda r: _f2(r["server_compute_ms"])),
    ("encode ms", lambda r: _f2(r["server_encode_ms"])),
    ("link ms", lambda r: _f2(r.get("server_link_ms"))),
    ("app ms", lambda r: _f2(r.get("server_app_ms"))),
    ("busy cores", lambda r: _f2(r.get("host_busy_cores"))),
    ("client cores", lambda r: _f2(r.get("client_cores"))),
    ("http cores", lambda r: _f2(r.get("http_cores"))),
    ("pipeline cores", lambda r: _f2(r.get("pipe_cores"))),
    ("gc ms/s", lambda r: _f2(r.get("gc_ms_per_s"))),
    ("full gcs", _full),
    ("ok", lambda r: str(r["ok"])),
    ("errors", lambda r: ", ".join(f"{k}: {v}" for k, v in sorted(r["errors"].items())) or "0"),
)


def _header() -> str:
    return "| " + " | ".join(t for t, _ in _COLUMNS) + " |\n|" + "---|" * len(_COLUMNS)


def _row(r: dict) -> str:
    return "| " + " | ".join(cell(r) for _, cell in _COLUMNS) + " |"


def markdown(result: dict) -> str:
    """The sweep as the markdown table it prints (``--results``)."""
    return "\n".join([_header(), *(_row(r) for r in result["levels"])])


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--url", help="base URL of a running server (loopback only)")
    where.add_argument("--spawn", action="store_true", help="start a server on a free loopback port, then stop it")
    p.add_argument("--device", default="auto", help="--spawn: the server's device (auto, cpu, cuda:N)")
    p.add_argument("--server-arg", action="append", default=[], help="--spawn: extra server option (repeatable)")
    p.add_argument("--http-workers", type=int, default=None,
                   help="--spawn: the server's --http-workers (HTTP worker processes; default: the server's, 1)")
    p.add_argument("--pipeline-workers", type=int, default=None,
                   help="--spawn: the server's --pipeline-workers (pipeline processes shared by the HTTP workers)")
    p.add_argument("--token", help="bearer token of the server")
    p.add_argument("--client-procs", type=int, default=1,
                   help="load-generating processes (a level's connections are split among them; one Python process "
                        "cannot read more than a few hundred MB/s of bodies)")
    p.add_argument("--client", choices=("raw", "httpx"), default="raw",
                   help="load connections: raw (a minimal keep-alive HTTP/1.1 client, rawhttp.py: the generator's own "
                        "cost stays small) or httpx (the library the trainers' Client uses)")
    p.add_argument("--levels", default="1,2,4,8,16,32,64", type=lambda s: [int(x) for x in s.split(",") if x],
                   help="comma-separated concurrency levels")
    p.add_argument("--duration", type=float, default=2.0, help="seconds per level")
    p.add_argument("--warmup", type=float, default=float(os.environ.get("LT_WARMUP", "0") or 0),
                   help="seconds of load at the first level before the levels, not measured (default: $LT_WARMUP, "
                        "else 0; from the environment so that device_run.sh's runs of an older tree take it too)")
    p.add_argument("--max-requests", type=int, default=100_000, help="most requests per level")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds per request")
    p.add_argument("--frames", type=int, default=1, help="frames of the sample scene (1: Image-to-Clips)")
    p.add_argument("--frame-size", type=int, nargs=2, default=(120, 160), metavar=("H", "W"))
    p.add_argument("--views", type=int, default=4, help="views per clip")
    p.add_argument("--resolution", type=int, nargs=2, default=(64, 64), metavar=("H", "W"))
    p.add_argument("--depth-dtype", choices=("float32", "float16"), default="float32")
    p.add_argument("--json", help="write the results as JSON to this file ('-': stdout)")
    p.add_argument("--quiet", action="store_true", help="no table")
    add_results_option(p)
    args = p.parse_args(argv)
    if not args.levels or min(args.levels) < 1 or max(args.levels) > 1024:
        p.error("levels must be between 1 and 1024")
    if not 0 < args.duration <= 600:
        p.error("duration must be in (0, 600] seconds")
    if not 0 <= args.warmup <= 600:
        p.error("warmup must be in [0, 600] seconds")
    if not 1 <= args.client_procs <= 64:
        p.error("--client-procs must be between 1 and 64")
    if args.http_workers is not None and (args.url or not 1 <= args.http_workers <= 256):
        p.error("--http-workers goes with --spawn, and must be between 1 and 256")
    if args.pipeline_workers is not None and (args.url or not 0 <= args.pipeline_workers <= 256):
        p.error("--pipeline-workers goes with --spawn, and must be between 0 and 256")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.url and not is_loopback_url(args.url):
        print(f"refusing {args.url!r}: only loopback URLs (127.0.0.0/8, ::1, localhost) are allowed", file=sys.stderr)
        return 2
    server = None
    if args.spawn:
        from puzzles_warp.server.process import ServerProcess

        workers = [] if args.http_workers is None else ["--http-workers", str(args.http_workers)]
        if args.pipeline_workers is not None:
            workers += ["--pipeline-workers", str(args.pipeline_workers)]
        server = ServerProcess(["--device", args.device, "--log-level", "warning", *workers, *args.server_arg],
                               env={"PUZZLES_WARP_TOKEN": args.token or ""})
        server.start()
        url = server.url
        args.server_pid = server.proc.pid
    else:
        url = args.url.rstrip("/")
    if args.client == "raw" and urlsplit(url).scheme != "http":
        args.client = "httpx"  # the raw client speaks plain http only
    try:
        result = rawhttp.run(sweep(url, args))
    finally:
        if server is not None:
            server.close()
    if args.json:
        text = json.dumps(result, indent=2)
        if args.json == "-":
            print(text)
        else:
            Path(args.json).write_text(text + "\n")
    append_results(args.results, "Service load test (`loadtest.py`)", [markdown(result)],
                   (f"Server: {result['device']}, {args.http_workers or 1} HTTP process(es), "
                    f"{args.pipeline_workers or 0} pipeline worker(s)" if args.spawn else f"Server: {result['device']} at {url}")
                   + f"; clips of {args.views} views of "
                   f"{args.resolution[0]}x{args.resolution[1]} from a cached {args.frame_size[1]}x{args.frame_size[0]} "
                   f"scene, {args.depth_dtype} depth, {result['body_bytes']:,} bytes a body; {args.duration:g} s a "
                   f"level" + (f" after {args.warmup:g} s of unmeasured load at the first" if args.warmup else "")
                   + f", {args.client_procs} load process(es), `{args.client}` client; latencies are nearest-rank "
                   "percentiles of every answer of the level.",
                   label=args.results_label)
    return 0


if __name__ == "__main__":
    sys.exit(main())
