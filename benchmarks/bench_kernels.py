"""Kernel timings on CPU and GPU, and GPU-vs-CPU parity of their outputs.

Two workloads (issue 2): one 640x480 frame (unproject, normals, overlap of two frames) and 8 views
of 224x224 rendered from it (splat, surface resolution, resample, agreement, coverage of 8
candidates x 256 patch points per view); plus the overlap matrix of 32 frames of 640x480.
Inputs live on the device; times are medians over repeated launches with a device sync each.

    python benchmarks/bench_kernels.py [--devices cpu,cuda:0] [--json out.json]
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import warp as wp

from common import add_results_option, append_results, device_name, gpu_info, save, table, timeit

from puzzles_warp import kernels
from puzzles_warp.camera import make_pose, rodrigues
from puzzles_warp.samples import intrinsics, sample_arrays


def _views(pose: np.ndarray, centre: np.ndarray, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """n cameras orbiting ``centre`` by 0..35 degrees, 224x224 with a 60 degree field of view."""
    K = np.tile(intrinsics(224, 224), (n, 1, 1))
    P = []
    for i in range(n):
        R = rodrigues(np.array([0.0, 1.0, 0.2]) / np.linalg.norm([0, 1, 0.2]), np.radians(5.0 * i))
        T = make_pose(R, centre - R @ centre)
        P.append(T @ pose)
    return K.astype(np.float32), np.stack(P).astype(np.float32)


def workloads(frames: dict) -> dict:
    """NumPy inputs of every kernel call."""
    depth = frames["depth"][:1]
    K = frames["K"][:1]
    pose = frames["camera_pose"][:1]
    rgb = frames["rgb"][:1]
    pts = kernels.unproject(depth, K, pose, device="cpu")
    valid = depth > 0
    nrm = kernels.normals(pts, valid, pose[:, :3, 3], device="cpu")
    flat = np.flatnonzero(valid.reshape(-1))
    points = pts.reshape(-1, 3)[flat]
    normals = nrm.reshape(-1, 3)[flat]
    colors = rgb.reshape(-1, 3)[flat]
    Kv, Pv = _views(pose[0].astype(np.float64), points.mean(0))
    # Coverage: 8 candidates for each of 8 views, each scoring a 16x16 grid of patch points.
    sel = flat[:: max(1, len(flat) // (8 * 256))][: 8 * 256]
    ranges = np.repeat(np.stack([np.arange(8) * 256, np.arange(8) * 256 + 256], 1), 8, axis=0).astype(np.int32)
    Kc = np.repeat(Kv, 8, axis=0)
    Pc = np.concatenate([_views(pose[0].astype(np.float64), points.mean(0), 8)[1] for _ in range(8)])
    Hm = np.tile(np.eye(3, dtype=np.float32), (8, 1, 1))
    Hm[:, 0, 0] = Hm[:, 1, 1] = 2.0
    Hm[:, 0, 2] = np.linspace(20, 380, 8)
    Hm[:, 1, 2] = 100
    # The views the homographies make (for agreement): K' = (Ks^-1 Hm)^-1, pose unchanged.
    Kview = np.linalg.inv(np.linalg.inv(K[0].astype(np.float64)) @ Hm.astype(np.float64)).astype(np.float32)
    vdepth = kernels.resample(rgb, depth, Hm, np.zeros(8, np.int32), 224, 224, device="cpu")[1]
    return {
        "frame": dict(depth=depth, K=K, pose=pose, rgb=rgb, pts=pts, valid=valid, centre=np.ascontiguousarray(pose[:, :3, 3]),
                      planes=kernels.surface_planes(pts, depth, pose, device="cpu")),
        "frames2": dict(depth=frames["depth"][:2], K=frames["K"][:2], pose=frames["camera_pose"][:2]),
        "cloud": dict(points=points, normals=normals, colors=colors, frame=np.zeros(len(flat), np.int32),
                      pixel=flat.astype(np.int32)),
        "views": dict(K=Kv, pose=Pv),
        "coverage": dict(points=pts.reshape(-1, 3)[sel].copy(), normals=nrm.reshape(-1, 3)[sel].copy(),
                         K=Kc, pose=Pc, ranges=ranges),
        "resample": dict(H=Hm, index=np.zeros(8, np.int32), vdepth=vdepth, vK=Kview, vpose=np.tile(pose[0], (8, 1, 1))),
    }


def calls(w: dict, frames32: dict | None):
    """(name, workload, callable(device) -> outputs) for every kernel."""
    f, c, v, cv, rs = w["frame"], w["cloud"], w["views"], w["coverage"], w["resample"]

    def splat(dev):
        return kernels.splat(c["points"], c["colors"], v["K"], v["pose"], 224, 224, return_index=True, device=dev)

    def resolve(dev):
        _, zs, _, idx = splat(dev)
        return kernels.resolve_surface(idx, zs, c["points"], c["normals"], c["frame"], c["pixel"], f["planes"],
                                       f["rgb"], f["K"], f["pose"], v["K"], v["pose"], device=dev)

    out = [
        ("unproject", "1 x 640x480", lambda d: kernels.unproject(f["depth"], f["K"], f["pose"], device=d)),
        ("normals", "1 x 640x480", lambda d: kernels.normals(f["pts"], f["valid"], f["centre"], device=d)),
        ("overlap_matrix", "2 x 640x480", lambda d: kernels.overlap_matrix(
            w["frames2"]["depth"], w["frames2"]["K"], w["frames2"]["pose"], 0.1, device=d)),
        ("splat", f"{len(c['points'])} pts -> 8 x 224x224", splat),
        ("resolve_surface", "8 x 224x224 (incl. splat)", resolve),
        ("surface_planes", "1 x 640x480", lambda d: kernels.surface_planes(f["pts"], f["depth"], f["pose"], device=d)),
        ("resample", "640x480 -> 8 x 224x224", lambda d: kernels.resample(
            f["rgb"], f["depth"], rs["H"], rs["index"], 224, 224, device=d)),
        ("agreement", "8 x 224x224", lambda d: kernels.agreement(
            rs["vdepth"], rs["vK"], rs["vpose"], rs["index"], f["depth"], f["K"], f["pose"], device=d)),
        ("coverage", "64 cands x 256 pts", lambda d: kernels.coverage(
            cv["points"], cv["normals"], cv["K"], cv["pose"], 224, 224, 100.0, point_ranges=cv["ranges"], device=d)),
    ]
    if frames32 is not None:
        out.append(("overlap_matrix", "32 x 640x480", lambda d: kernels.overlap_matrix(
            frames32["depth"], frames32["K"], frames32["pose"], 0.1, device=d)))
    return out


_DTYPES = {
    "depth": wp.float32, "K": wp.mat33, "pose": wp.mat44, "pts": wp.vec3, "valid": wp.bool, "rgb": wp.vec3ub,
    "points": wp.vec3, "normals": wp.vec3, "colors": wp.vec3ub, "frame": wp.int32, "pixel": wp.int32,
    "ranges": wp.int32, "H": wp.mat33, "index": wp.int32, "vdepth": wp.float32, "vK": wp.mat33, "vpose": wp.mat44, "centre": wp.vec3, "planes": wp.vec4,
}


def on_device(w: dict, dev: str) -> dict:
    """The workload with every array moved to ``dev`` once: timings exclude host-device copies
    and outputs stay on the device (Warp in, Warp out)."""
    out = {}
    for group, arrays in w.items():
        out[group] = {}
        for k, a in arrays.items():
            dtype = _DTYPES[k]
            shape = getattr(dtype, "_shape_", ())
            a = np.ascontiguousarray(a)
            out[group][k] = wp.array(a, dtype=dtype, device=dev) if shape or dtype is not wp.bool else wp.array(a, dtype=wp.bool, device=dev)
    return out


def compare(a, b) -> tuple[bool, float]:
    """(bit-identical, max abs difference) of two tuples of outputs."""
    a = a if isinstance(a, tuple) else (a,)
    b = b if isinstance(b, tuple) else (b,)
    same, diff = True, 0.0
    for x, y in zip(a, b):
        x = x.numpy() if hasattr(x, "numpy") else np.asarray(x)
        y = y.numpy() if hasattr(y, "numpy") else np.asarray(y)
        same &= bool(np.array_equal(x, y))
        if x.size:
            diff = max(diff, float(np.max(np.abs(x.astype(np.float64) - y.astype(np.float64)))))
    return same, diff


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--devices", default=None, help="comma-separated Warp devices (default: cpu and cuda:0 if present)")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--json", default=None, help="write the results as JSON here")
    ap.add_argument("--no-32", action="store_true", help="skip the 32-frame overlap matrix")
    add_results_option(ap)
    args = ap.parse_args(argv)
    wp.init()
    devices = args.devices.split(",") if args.devices else ["cpu"] + (["cuda:0"] if wp.is_cuda_available() else [])
    frames = sample_arrays(2, 480, 640, kind="orbit")
    frames32 = None if args.no_32 else sample_arrays(32, 480, 640, kind="loop")
    w = workloads(frames)
    if frames32 is not None:
        w["f32"] = {"depth": frames32["depth"], "K": frames32["K"], "pose": frames32["camera_pose"]}
    per_device = {dev: on_device(w, dev) for dev in devices}
    names = [(n, l) for n, l, _ in calls(w, frames32)]
    rows = []
    for ci, (name, load) in enumerate(names):
        row = {"kernel": name, "workload": load}
        outs = {}
        for dev in devices:
            wd = per_device[dev]
            fn = calls(wd, wd.get("f32"))[ci][2]
            heavy = load.startswith("32 x")  # ~20 s a launch on one CPU thread
            rep = args.repeat if dev != "cpu" else (1 if heavy else max(3, args.repeat // 4))
            r = timeit(lambda: fn(dev), dev, repeat=rep, warmup=0 if (heavy and dev == "cpu") else 3)
            row[f"{dev} median ms"] = r["median_ms"]
            outs[dev] = fn(dev)
        if len(devices) > 1:
            same, diff = compare(outs[devices[0]], outs[devices[1]])
            row["identical"] = "yes" if same else f"no (max diff {diff:.3g})"
            row["speed-up"] = row[f"{devices[0]} median ms"] / max(row[f"{devices[1]} median ms"], 1e-9)
        rows.append(row)
        print(f"{name:16s} {load:28s} " + " ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items() if k not in ("kernel", "workload")), flush=True)
    cols = ["kernel", "workload"] + [f"{d} median ms" for d in devices] + (["speed-up", "identical"] if len(devices) > 1 else [])
    print()
    print("devices:", ", ".join(f"{d} = {device_name(d)}" for d in devices), gpu_info())
    print(table(rows, cols))
    append_results(args.results, "Kernels (`bench_kernels.py`)", [table(rows, cols)],
                   f"Medians over {args.repeat} launches on a GPU, {max(3, args.repeat // 4)} on the CPU"
                   + ("" if args.no_32 else " (the CPU's 32-frame matrix: one launch, no warm-up)")
                   + ", after 3 warm-up launches that compile the kernels.",
                   label=args.results_label)
    save(args.json, {"devices": {d: device_name(d) for d in devices}, "gpu": gpu_info(), "rows": rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
