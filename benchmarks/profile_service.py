"""Where a serving process's time goes under load: py-spy samples of two HTTP worker processes
(with ``--pipeline-workers``: of one HTTP process and two pipeline processes).

Starts the service (``--http-workers N``) on a free loopback port, drives it with ``loadtest.py``
at one concurrency, and meanwhile records two of its processes with py-spy (a sampling profiler;
``pip install py-spy``, not a dependency of the project): one sampling only the thread that holds
the GIL (``--gil``: what the interpreter lock is spent on), one sampling every thread that is
running (CPU). Prints, per recording, the share of samples by thread role and the top frames by
self time, and writes the raw collapsed stacks to ``--out``.

    python benchmarks/profile_service.py --device cuda:0 --http-workers 8 --concurrency 32 --seconds 8 --out prof/
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

HERE = Path(__file__).resolve().parent

def role_of(stack: str) -> str:
    """The thread's role in a serving process, from one sampled stack (``--threads`` puts the
    thread's name in its first frame)."""
    thread = stack.split(";", 1)[0]
    if "puzzles-warp-worker" in thread:
        return "pipeline worker"
    if "MainThread" in thread:
        return "event loop (pipeline links)" if "pipeline_worker" in stack else "event loop (HTTP)"
    if "encode_clip_buffer" in stack or "write_safetensors" in stack:
        return "encode (thread pool)"
    if "AnyIO" in thread:
        return "thread pool, other"
    return "other: " + thread.split(": ", 1)[-1][:40]


def summarize(raw: Path, top: int, expected: float | None = None) -> str:
    """Shares by role and the top self-time frames of a py-spy ``--format raw`` file; with
    ``expected`` (seconds x rate), the samples as a fraction of it: the share of the time the GIL
    was held (``--gil``), or the mean number of threads running (every thread)."""
    by_role: Counter = Counter()
    self_time: Counter = Counter()
    total = 0
    for line in raw.read_text().splitlines():
        stack, _, n = line.rpartition(" ")
        if not n.isdigit():
            continue
        n = int(n)
        total += n
        by_role[role_of(stack)] += n
        self_time[stack.split(";")[-1]] += n
    if not total:
        return f"{raw.name}: no samples"
    busy = f", {total / expected:.2f} of seconds x rate" if expected else ""
    lines = [f"{raw.name}: {total} samples{busy}"]
    lines += [f"  {k:<24} {v / total:6.1%}" for k, v in by_role.most_common()]
    lines.append("  top frames by self time:")
    lines += [f"    {v / total:6.1%}  {k[:140]}" for k, v in self_time.most_common(top)]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--http-workers", type=int, default=8)
    ap.add_argument("--pipeline-workers", type=int, default=0,
                    help="shared pipeline processes (the server's --pipeline-workers); given, one HTTP process and "
                         "two pipeline processes are recorded")
    ap.add_argument("--concurrency", type=int, default=32)
    ap.add_argument("--client-procs", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=8.0, help="seconds recorded (the load runs 6 s longer)")
    ap.add_argument("--rate", type=int, default=250, help="py-spy samples per second")
    ap.add_argument("--top", type=int, default=25)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--resolution", type=int, nargs=2, default=(224, 224), metavar=("H", "W"))
    ap.add_argument("--frame-size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    ap.add_argument("--out", default="profile_service")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE.parent))
    from puzzles_warp.server.process import ServerProcess

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    server = ServerProcess(["--device", args.device, "--log-level", "info",
                            "--http-workers", str(args.http_workers), "--pipeline-workers", str(args.pipeline_workers)])
    server.start()
    try:
        pids = sorted(server.ready_pids)
        targets = [(pids[0], "gil", ["--gil"]), (pids[-1], "cpu", [])]
        if args.pipeline_workers:
            pool = sorted(int(p) for p in re.findall(r"started pipeline worker \d+ \(pid (\d+)\)", server.log()))
            targets = [(pids[0], "http_gil", ["--gil"]), (pool[0], "pipeline_gil", ["--gil"]),
                       (pool[-1], "pipeline_cpu", [])]
        load = subprocess.Popen(
            [sys.executable, str(HERE / "loadtest.py"), "--url", server.url, "--levels", str(args.concurrency),
             "--client-procs", str(args.client_procs), "--duration", str(args.seconds + 6),
             "--frame-size", *map(str, args.frame_size), "--views", str(args.views), "--resolution", *map(str, args.resolution)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        time.sleep(4)  # the level's connections open and the processes reach a steady state
        spies = []
        for pid, name, extra in targets:
            path = out / f"pyspy_{name}_{pid}.txt"
            spies.append((path, subprocess.Popen(
                ["py-spy", "record", "--pid", str(pid), "--duration", str(int(args.seconds)), "--rate", str(args.rate),
                 "--format", "raw", "--threads", "--nonblocking", "-o", str(path), *extra],
                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
        for path, spy in spies:
            _, err = spy.communicate(timeout=args.seconds + 60)
            if spy.returncode != 0:
                print(f"py-spy failed for {path.name}: {err[-500:]}", file=sys.stderr)
        text, _ = load.communicate(timeout=args.seconds + 120)
        print(text.strip().splitlines()[-1] if text.strip() else "(no load output)")
        print(f"concurrency {args.concurrency}, {args.http_workers} HTTP processes, {args.pipeline_workers} pipeline "
              f"processes, {args.client_procs} load processes")
        for path, _ in spies:
            if path.exists():
                print(summarize(path, args.top, args.seconds * args.rate))
    finally:
        server.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
