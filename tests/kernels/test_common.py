"""CPU launches split over threads (``kernels._common.launch_by_view``): the same outputs for any
number of threads, balanced splits, failures re-raised."""

from __future__ import annotations

import os

import numpy as np
import pytest
import warp as wp

from puzzles_warp import kernels
from puzzles_warp.kernels import _common
from puzzles_warp.kernels import reference as ref
from puzzles_warp.samples import SampleScene, intrinsics, trajectory


@pytest.fixture
def threads():
    """Run a test body at a given thread count, then restore the process-wide setting."""
    before = _common.cpu_threads()
    yield _common.set_cpu_threads
    _common.set_cpu_threads(before)


def test_split_bounds_cover_and_balance():
    assert _common.split_bounds(np.ones(8), 3) == [(0, 3), (3, 6), (6, 8)]
    # One heavy view alone; the light ones together.
    assert _common.split_bounds(np.array([10.0, 1, 1, 1, 1]), 2) == [(0, 1), (1, 5)]
    assert _common.split_bounds(np.ones(2), 8) == [(0, 1), (1, 2)]
    assert _common.split_bounds(np.zeros(4), 2) == [(0, 2), (2, 4)]
    assert _common.split_bounds(np.ones(0), 4) == []
    for w in (np.random.default_rng(0).random(17), np.r_[np.zeros(5), 1.0, np.zeros(5)]):
        b = _common.split_bounds(w, 4)
        assert b[0][0] == 0 and b[-1][1] == len(w)
        assert all(lo < hi for lo, hi in b) and all(b[i][1] == b[i + 1][0] for i in range(len(b) - 1))


def test_set_cpu_threads_validates(threads):
    with pytest.raises(ValueError, match="threads"):
        threads(0)
    threads(3)
    assert _common.cpu_threads() == 3


def test_run_all_reraises_after_all_finish(threads):
    threads(3)
    done = []

    def fn(i):
        if i == 1:
            raise RuntimeError("boom")
        done.append(i)

    with pytest.raises(RuntimeError, match="boom"):
        _common.run_all(fn, [0, 1, 2, 3])
    assert sorted(done) == [0, 2, 3]


def _render_inputs():
    scene = SampleScene(1)
    H, W = 60, 80
    K = intrinsics(H, W)
    pose = trajectory(1, "orbit")[0]
    rgb, depth = scene.render(pose, K, H, W)
    pts = ref.unproject(depth[None], K[None], pose[None])
    valid = depth[None] > 0
    flat = np.flatnonzero(valid.reshape(-1))
    centre = pts.reshape(-1, 3)[flat].mean(0)
    poses = []
    for a in (0, 12, -20, 30, 8, -35, 16):
        c, s = np.cos(np.deg2rad(a)), np.sin(np.deg2rad(a))
        R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
        T = pose.astype(np.float64).copy()
        T[:3, :3] = R @ T[:3, :3]
        T[:3, 3] = R @ (T[:3, 3] - centre) + centre
        poses.append(T)
    Pv = np.stack(poses).astype(np.float32)
    Kv = np.stack([K * np.array([[z, 1, z], [1, z, z], [1, 1, 1]], np.float32) for z in (1, 1.3, 0.8, 1, 1.6, 1, 1.2)])
    return dict(rgb=rgb, depth=depth, K=K, pose=pose, pts=pts, flat=flat, Kv=Kv, Pv=Pv, H=H, W=W)


def _all_kernels(d):
    pts = d["pts"].reshape(-1, 3)[d["flat"]]
    cols = d["rgb"].reshape(-1, 3)[d["flat"]]
    nrm = ref.normals(d["pts"], d["depth"][None] > 0, d["pose"][None, :3, 3]).reshape(-1, 3)[d["flat"]]
    V = len(d["Kv"])
    out = {}
    ranges = np.stack([[0, len(pts)], [len(pts) // 3, len(pts)]] * 4)[:V].astype(np.int32)
    out["splat"] = kernels.splat(pts, cols, d["Kv"], d["Pv"], d["H"], d["W"], radius=np.arange(V) % 2,
                                 point_ranges=ranges, return_index=True, device="cpu")
    out["splat_full"] = kernels.splat(pts, cols, d["Kv"], d["Pv"], d["H"], d["W"], device="cpu")
    _, zs, _, idx = out["splat"]
    planes = ref.surface_planes(d["pts"], d["depth"][None], d["pose"][None])
    out["surface"] = kernels.resolve_surface(
        idx, zs, pts, nrm, np.zeros(len(pts), np.int32), d["flat"].astype(np.int32), planes, d["rgb"][None],
        d["K"][None], d["pose"][None], d["Kv"], d["Pv"], device="cpu")
    depth_v, _, _, source = out["surface"]
    out["agreement"] = kernels.agreement(depth_v, d["Kv"], d["Pv"], source, d["depth"][None], d["K"][None],
                                         d["pose"][None], neighbourhood=True, device="cpu")
    out["agreement_views"] = kernels.agreement(depth_v, d["Kv"], d["Pv"], np.zeros(V, np.int32), d["depth"][None],
                                               d["K"][None], d["pose"][None], device="cpu")
    Hm = np.stack([np.eye(3, dtype=np.float32) * s for s in (1, 2, 1, 0.5, 1, 1.5, 1)])
    Hm[:, 2, 2] = 1
    out["resample"] = kernels.resample(d["rgb"][None], d["depth"][None], Hm, np.zeros(V, np.int32), d["H"], d["W"],
                                       taps=np.array([1, 2, 1, 3, 1, 2, 4], np.int32), device="cpu")
    return out


def test_kernels_give_the_same_outputs_on_any_number_of_threads(threads):
    d = _render_inputs()
    threads(1)
    want = _all_kernels(d)
    for n in (2, 3, 7, 16):
        threads(n)
        got = _all_kernels(d)
        for name in want:
            for a, b in zip(want[name], got[name]):
                np.testing.assert_array_equal(a, b, err_msg=f"{name} with {n} threads")


def test_split_launch_uses_several_threads(threads, monkeypatch):
    threads(3)
    seen = set()
    real = wp.launch

    def spy(kernel, *a, **k):
        import threading
        import time

        seen.add(threading.get_ident())
        # Long enough that a pool thread done with its part cannot also take the next one before
        # the other pool thread wakes (the pool's threads are idle ones reused from earlier tests).
        time.sleep(0.05)
        return real(kernel, *a, **k)

    monkeypatch.setattr(_common.wp, "launch", spy)
    d = _render_inputs()
    _, zs, _, idx = kernels.splat(d["pts"].reshape(-1, 3)[d["flat"]], d["rgb"].reshape(-1, 3)[d["flat"]], d["Kv"],
                                  d["Pv"], d["H"], d["W"], return_index=True, device="cpu")
    assert len(seen) == 3


def _split_kernels_in_child(conn):
    d = _render_inputs()
    out = _all_kernels(d)
    conn.send(np.asarray(out["surface"][0]).sum())


@pytest.mark.skipif(not hasattr(os, "fork"), reason="fork only")
def test_a_forked_child_gets_its_own_pool(threads):
    # DataLoader workers fork: the pool threads of the parent do not exist in the child, which must
    # start its own instead of queueing work that never runs.
    import multiprocessing as mp

    threads(3)
    d = _render_inputs()
    want = np.asarray(_all_kernels(d)["surface"][0]).sum()  # the parent's pool now exists
    ctx = mp.get_context("fork")
    a, b = ctx.Pipe()
    p = ctx.Process(target=_split_kernels_in_child, args=(b,))
    p.start()
    try:
        assert a.poll(120), "the forked child hung"
        assert a.recv() == want
        p.join(30)
        assert p.exitcode == 0
    finally:
        if p.is_alive():
            p.kill()


@pytest.mark.parametrize("value", ["abc", "0", "-3", "1.5"])
def test_cpu_threads_from_the_environment_must_be_positive_integers(monkeypatch, value):
    from puzzles_warp.kernels import _common

    monkeypatch.setenv("PUZZLES_WARP_CPU_THREADS", value)
    with pytest.raises(ValueError, match="PUZZLES_WARP_CPU_THREADS"):
        _common._default_cpu_threads()
    monkeypatch.setenv("PUZZLES_WARP_CPU_THREADS", "3")
    assert _common._default_cpu_threads() == 3


_RACE = '''
import sys, tempfile, threading
import warp as wp
wp.config.mode = "debug"  # bounds and tile-storage checks in every kernel
wp.config.kernel_cache_dir = tempfile.mkdtemp()
import puzzles_warp.kernels  # noqa: F401  (chooses the tile storage)
assert wp.config.enable_tiles_in_stack_memory is not True

@wp.kernel
def busy(a: wp.array(dtype=float), n: int):
    i = wp.tid()
    s = float(0.0)
    for k in range(n):
        s += wp.sin(float(k + i))
    a[i] = s

wp.load_module(busy.module, device="cpu")
arrs = [wp.zeros(64, dtype=float, device="cpu") for _ in range(2)]
def worker(j):
    for _ in range(400):
        wp.launch(busy, dim=64, inputs=[arrs[j], 50], device="cpu")
ts = [threading.Thread(target=worker, args=(j,)) for j in range(2)]
for t in ts: t.start()
for t in ts: t.join()
'''


def test_concurrent_cpu_launches_do_not_share_tile_storage(tmp_path):
    """Two threads launching CPU kernels at once, as launch_by_view does. With Warp's default tile
    storage (stack memory behind one static pointer on x86-64) this script dies of SIGSEGV in debug
    mode within a few hundred launches (Warp 1.19, checked when this test was written); with the
    package's choice it runs through. In a child process: debug mode builds its own modules."""
    import subprocess
    import sys

    script = tmp_path / "race.py"  # a file: Warp reads a kernel's source back
    script.write_text(_RACE)
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, (proc.returncode, proc.stderr[-2000:])


@pytest.mark.parametrize("pack", [True, None])
def test_upload_packed_gives_each_array_its_values_and_type(device, pack):
    rng = np.random.default_rng(3)
    items = [(rng.random((3, 3, 3)).astype(np.float32), wp.mat33), (rng.random((2, 4, 4)), wp.mat44),
             (np.array([5, -1, 7]), wp.int32), (np.array([True, False]), wp.bool),
             (rng.random((1, 3, 3)), wp.mat33d), (np.zeros(0, np.int64), wp.int32)]
    got = kernels.upload_packed(items, wp.get_device(device), pack=pack)
    for (a, dt), w in zip(items, got):
        assert w.dtype == dt and w.device == wp.get_device(device)
        want = np.asarray(a, dtype=wp.dtype_to_numpy(getattr(dt, "_wp_scalar_type_", dt)))
        np.testing.assert_array_equal(w.numpy(), want)
    # Packed arrays are views of one upload, 256-byte aligned, which they keep alive.
    if pack or wp.get_device(device).is_cuda:
        bases = {id(w._ref) for w in got}
        base = got[0]._ref
        assert len(bases) == 1 and all((w.ptr - base.ptr) % 256 == 0 for w in got)
    with pytest.raises(ValueError, match="mat33"):
        kernels.upload_packed([(np.zeros((2, 4)), wp.mat33)], wp.get_device(device), pack=True)
    # One matrix is an array of one, as to_warp makes it; Warp arrays are refused (no hidden moves).
    (one,) = kernels.upload_packed([(np.eye(3), wp.mat33)], wp.get_device(device), pack=True)
    assert one.shape == (1,) and np.array_equal(one.numpy()[0], np.eye(3))
    with pytest.raises(ValueError, match="not Warp arrays"):
        kernels.upload_packed([(wp.zeros(3, dtype=wp.int32, device=device), wp.int32)], wp.get_device(device))
