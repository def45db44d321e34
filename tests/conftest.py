"""Shared fixtures: the devices to run on, the real TUM frame, seeded RNGs, benchmark scripts."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import numpy as np
import pytest

from puzzles_warp.camera import invert_pose

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PUZZLES_WARP_DATA", REPO.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def bench_script():
    """``load(name)``: the module of ``benchmarks/<name>.py`` (scripts, not a package), imported once."""
    loaded = {}

    def load(name: str):
        if name not in loaded:
            spec = importlib.util.spec_from_file_location(name, REPO / "benchmarks" / f"{name}.py")
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            loaded[name] = mod
        return loaded[name]

    return load


def _devices() -> list[str]:
    import warp as wp

    devices = ["cpu"]
    if wp.is_cuda_available():
        devices.append("cuda:0")
    return devices


@pytest.fixture(params=_devices())
def device(request) -> str:
    """Every device test runs once per available Warp device (CPU always, CUDA when present)."""
    return request.param


@pytest.fixture(scope="session")
def tum_frame() -> dict:
    """The real Kinect frame of ../shared/data/tum1: rgb uint8, depth float32 metres, K."""
    import cv2

    root = DATA / "tum1"
    if not root.is_dir():
        pytest.skip(f"real test data not found at {root} (set PUZZLES_WARP_DATA)")
    meta = json.loads((root / "intrinsics.json").read_text())
    bgr = cv2.imread(str(root / "color.png"), cv2.IMREAD_COLOR)
    raw = cv2.imread(str(root / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert bgr is not None and raw is not None and raw.dtype == np.uint16
    K = np.array(
        [[meta["fx"], 0, meta["cx"]], [0, meta["fy"], meta["cy"]], [0, 0, 1]], dtype=np.float32
    )
    return {
        "rgb": np.ascontiguousarray(bgr[:, :, ::-1]),
        "depth": (raw.astype(np.float32) / np.float32(meta["depth_scale"])),
        "K": K,
    }


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


# Exact views (crops, homographies): float32 storage of depth, K and pose limits the agreement to
# ~1e-6 relative; DESIGN asks for 1e-4.
EXACT_RTOL = 1e-4
# Pixel-border ties: the view's resampler and this check reach the source position by different
# float paths; within this band either neighbour may be the nearest pixel.
TIE_PX = 4e-3


def _source_lookup(view, frame):
    """Per valid pixel of ``view``: position ``p`` and depth ``z`` in ``frame`` (float64)."""
    H, W = view.depth.shape
    v, u = np.nonzero(view.valid)
    d = view.depth[v, u].astype(np.float64)
    K = view.K.astype(np.float64)
    Xc = np.stack([(u - K[0, 2]) / K[0, 0] * d, (v - K[1, 2]) / K[1, 1] * d, d], -1)
    T = view.camera_pose.astype(np.float64)
    Xw = Xc @ T[:3, :3].T + T[:3, 3]
    Ts = invert_pose(frame.pose.astype(np.float64))
    Xs = Xw @ Ts[:3, :3].T + Ts[:3, 3]
    zs = Xs[:, 2]
    Ks = frame.K.astype(np.float64)
    with np.errstate(all="ignore"):
        px = Ks[0, 0] * Xs[:, 0] / zs + Ks[0, 2]
        py = Ks[1, 1] * Xs[:, 1] / zs + Ks[1, 2]
    return (v, u), np.stack([px, py], -1), zs, Xw


def _check_view(view, frames, *, colour=True):
    """Assert DESIGN.md section 1 for one view; return the fraction of agreeing valid pixels."""
    assert view.rgb.dtype == np.uint8 and view.depth.dtype == np.float32 and view.valid.dtype == bool
    assert np.all(np.isfinite(view.depth)) and np.array_equal(view.valid, view.depth > 0)
    assert view.K.dtype == np.float32 and view.camera_pose.dtype == np.float32
    R = view.camera_pose[:3, :3].astype(np.float64)
    assert np.abs(R.T @ R - np.eye(3)).max() < 1e-5 and np.linalg.det(R) > 0
    n = int(view.valid.sum())
    if n == 0:
        return 1.0
    exact = view.meta["render"] == "homography"
    # Colour is compared with the source's bilinear colour, which a downscaled view (averaging
    # taps x taps samples per pixel) legitimately departs from on fine texture: check it where the
    # view samples the source at about its own resolution or finer.
    colour = colour and view.K[0, 0] >= 0.75 * frames[view.meta["source_frame"]].K[0, 0]
    sources = [frames[view.meta["source_frame"]]] if exact or len(frames) == 1 else frames
    ok = np.zeros(n, bool)
    col_err = np.full(n, np.inf)
    for f in sources:
        (vv, uu), p, zs, _ = _source_lookup(view, f)
        Hs, Ws = f.depth.shape
        inside = (zs > 0) & (p[:, 0] >= -0.5) & (p[:, 0] < Ws - 0.5) & (p[:, 1] >= -0.5) & (p[:, 1] < Hs - 0.5)
        px = np.where(inside, p[:, 0], 0)
        py = np.where(inside, p[:, 1], 0)
        if exact:
            good = np.zeros(n, bool)
            for dx in (-TIE_PX, 0.0, TIE_PX):
                for dy in (-TIE_PX, 0.0, TIE_PX):
                    qx = np.clip(np.floor(px + dx + 0.5), 0, Ws - 1).astype(int)
                    qy = np.clip(np.floor(py + dy + 0.5), 0, Hs - 1).astype(int)
                    D = f.depth[qy, qx].astype(np.float64)
                    good |= (D > 0) & (np.abs(zs - D) <= EXACT_RTOL * D)
        else:
            x0 = np.floor(px).astype(int)
            y0 = np.floor(py).astype(int)
            lo = np.full(n, np.inf)
            hi = np.full(n, -np.inf)
            for ox in (0, 1):
                for oy in (0, 1):
                    xi, yi = x0 + ox, y0 + oy
                    inb = (xi >= 0) & (xi < Ws) & (yi >= 0) & (yi < Hs)
                    D = f.depth[np.clip(yi, 0, Hs - 1), np.clip(xi, 0, Ws - 1)].astype(np.float64)
                    use = inb & (D > 0)
                    lo = np.where(use, np.minimum(lo, D), lo)
                    hi = np.where(use, np.maximum(hi, D), hi)
            good = (zs >= lo * (1 - EXACT_RTOL)) & (zs <= hi * (1 + EXACT_RTOL))
        good &= inside
        ok |= good
        if colour:
            # Colour "up to resampling": compare with the source's bilinear colour at p.
            x0 = np.clip(np.floor(px), 0, Ws - 2).astype(int) if Ws > 1 else np.zeros(n, int)
            y0 = np.clip(np.floor(py), 0, Hs - 2).astype(int) if Hs > 1 else np.zeros(n, int)
            ax = np.clip(px - x0, 0, 1)[:, None] if Ws > 1 else np.zeros((n, 1))
            ay = np.clip(py - y0, 0, 1)[:, None] if Hs > 1 else np.zeros((n, 1))
            img = f.rgb.astype(np.float64)
            x1 = np.minimum(x0 + 1, Ws - 1)
            y1 = np.minimum(y0 + 1, Hs - 1)
            bil = (img[y0, x0] * (1 - ax) * (1 - ay) + img[y0, x1] * ax * (1 - ay)
                   + img[y1, x0] * (1 - ax) * ay + img[y1, x1] * ax * ay)
            e = np.abs(view.rgb[vv, uu].astype(np.float64) - bil).mean(axis=1)
            col_err = np.where(good, np.minimum(col_err, e), col_err)
    frac = ok.mean()
    assert frac == 1.0, f"view {view.meta['index']} ({view.meta['render']}): {1 - frac:.2%} of valid pixels disagree"
    if colour:
        # Bilinear vs barycentric or supersampled (downscaled views average taps x taps samples)
        # colour differ on the procedural textures' fine detail; a wrong source pixel would be off
        # by tens of levels, the median pixel of a right one is within a few.
        assert np.median(col_err) < 8.0, f"view {view.meta['index']}: median colour error {np.median(col_err):.1f}"
    a = view.meta["agreement"]
    assert a["valid_pixels"] == n and a["agree_fraction"] == 1.0
    return frac


def all_views_consistent(clip, frames):
    for v in clip.views:
        check_view(v, frames)




@pytest.fixture(scope="session")
def check_view():
    """``check_view(view, frames)``: assert DESIGN.md section 1 for one view (independent NumPy
    check: world point of every valid pixel looked up in its source frame(s))."""
    return _check_view


@pytest.fixture(scope="session")
def check_clip():
    """``check_clip(clip, frames)``: every view of a clip passes ``check_view``."""

    def check(clip, frames) -> None:
        for v in clip.views:
            _check_view(v, frames)

    return check
