"""The floors the service's stages are measured against, on this host: memory copy bandwidth,
loopback TCP bandwidth for clip-sized bodies, and Warp's launch latency.

* ``copy``: one NumPy copy of a ``--copy-mb`` MB array into another (GB/s, best of ``--repeat``);
* ``loopback``: ``--connections`` TCP connections on 127.0.0.1, each sending ``--body-mb`` MB bodies
  to a reader thread that receives them into a reused buffer for ``--seconds`` (GB/s summed, and
  the bodies a second that makes at 2.82 MB a clip);
* ``launch``: an empty Warp kernel of one thread launched ``--launches`` times on each device
  (microseconds a launch, the Python and driver cost every launch pays; median of 5 rounds);
* ``array from host``, ``empty array``, ``to host (sync)``: the other calls a batch makes many
  times (eight cameras uploaded into a new array; a new ``[8, 224, 224]`` array; a small array
  brought back, which waits for the device), microseconds each.

    python benchmarks/bench_floors.py [--connections 1,4] [--devices cpu,cuda:0] [--json out.json]

Loopback only: the sockets bind 127.0.0.1.
"""
import argparse
import json
import socket
import threading
import time

import numpy as np
import warp as wp

ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
ap.add_argument("--copy-mb", type=float, default=64.0)
ap.add_argument("--body-mb", type=float, default=2.82)
ap.add_argument("--connections", default="1,4")
ap.add_argument("--seconds", type=float, default=2.0)
ap.add_argument("--launches", type=int, default=2000)
ap.add_argument("--devices", default=None, help="Warp devices for the launch figure (default: cpu and every CUDA device)")
ap.add_argument("--repeat", type=int, default=5)
ap.add_argument("--json", default=None)
args = ap.parse_args()
wp.config.quiet = True
wp.init()
rows = []


def copy_floor() -> float:
    n = int(args.copy_mb * 1e6)
    a, b = np.ones(n, np.uint8), np.empty(n, np.uint8)
    np.copyto(b, a)
    best = min(_timed(lambda: np.copyto(b, a)) for _ in range(args.repeat))
    return n / best / 1e9


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def loopback_floor(connections: int) -> float:
    body = memoryview(np.ones(int(args.body_mb * 1e6), np.uint8)).cast("B")
    server = socket.create_server(("127.0.0.1", 0))
    port = server.getsockname()[1]
    received = [0] * connections
    stop = threading.Event()

    def reader(conn: socket.socket, slot: int) -> None:
        buf = bytearray(1 << 20)
        with conn:
            while True:
                n = conn.recv_into(buf)
                if not n:
                    return
                received[slot] += n

    def writer(slot: int) -> None:
        with socket.create_connection(("127.0.0.1", port)) as s:
            while not stop.is_set():
                s.sendall(body)

    readers = []
    for slot in range(connections):
        w = threading.Thread(target=writer, args=(slot,), daemon=True)
        w.start()
        conn, _ = server.accept()
        readers.append(threading.Thread(target=reader, args=(conn, slot), daemon=True))
        readers[-1].start()
        readers[-1].writer = w
    time.sleep(0.2)  # past slow start
    start, t0 = sum(received), time.perf_counter()
    time.sleep(args.seconds)
    moved, dt = sum(received) - start, time.perf_counter() - t0
    stop.set()
    for r in readers:
        r.writer.join(timeout=10)
        r.join(timeout=10)
    server.close()
    return moved / dt / 1e9


@wp.kernel
def _nothing(a: wp.array(dtype=wp.float32)):
    a[wp.tid()] = 0.0


def per_call_us(fn, device: str, calls: int) -> float:
    """Microseconds a call of ``fn``: median of 5 rounds of ``calls``, the device synchronised
    after each round (after one call to warm up)."""
    calls = max(1, calls)
    fn()
    wp.synchronize_device(device)
    rounds = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        wp.synchronize_device(device)
        rounds.append((time.perf_counter() - t0) / calls)
    return float(np.median(rounds) * 1e6)


def launch_floor(device: str) -> float:
    a = wp.zeros(1, dtype=wp.float32, device=device)
    return per_call_us(lambda: wp.launch(_nothing, dim=1, inputs=[a], device=device), device, args.launches)


def small_floors(device: str) -> dict[str, float]:
    """Microseconds of the other fixed costs a batch pays per call: an array made from a small host
    array (a camera: allocation and upload), an empty array, and a small array brought back to the
    host (a device synchronisation and a download)."""
    K = np.eye(3, dtype=np.float32)[None].repeat(8, 0)
    back = wp.zeros(16, dtype=wp.float32, device=device)
    cases = {
        "array from host": lambda: wp.array(K, dtype=wp.mat33, device=device),
        "empty array": lambda: wp.empty((8, 224, 224), dtype=wp.float32, device=device),
        "to host (sync)": lambda: back.numpy(),
    }
    return {name: per_call_us(fn, device, args.launches // 4) for name, fn in cases.items()}


gbs = copy_floor()
rows.append({"floor": "copy", "what": f"{args.copy_mb:g} MB NumPy copy", "value": round(gbs, 2), "unit": "GB/s"})
print(f"copy: {gbs:.2f} GB/s ({args.copy_mb:g} MB, best of {args.repeat})")
for n in [int(c) for c in args.connections.split(",")]:
    gbs = loopback_floor(n)
    rows.append({"floor": "loopback", "connections": n, "value": round(gbs, 2), "unit": "GB/s",
                 "bodies_per_s": round(gbs * 1e9 / (args.body_mb * 1e6), 1)})
    print(f"loopback, {n} connection(s): {gbs:.2f} GB/s = {gbs * 1e9 / (args.body_mb * 1e6):.0f} bodies of "
          f"{args.body_mb:g} MB a second")
devices = args.devices.split(",") if args.devices else ["cpu"] + [str(d) for d in wp.get_cuda_devices()]
for d in devices:
    us = launch_floor(d)
    rows.append({"floor": "launch", "device": d, "value": round(us, 2), "unit": "us"})
    print(f"launch on {d}: {us:.2f} us (empty kernel, median of 5 rounds of {args.launches})")
    for name, us in small_floors(d).items():
        rows.append({"floor": name, "device": d, "value": round(us, 2), "unit": "us"})
        print(f"{name} on {d}: {us:.2f} us (median of 5 rounds of {max(1, args.launches // 4)})")
if args.json:
    with open(args.json, "w") as f:
        json.dump({"rows": rows}, f, indent=2)
