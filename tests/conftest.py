"""Shared fixtures: the devices to run on, the real TUM frame, seeded RNGs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("PUZZLES_WARP_DATA", REPO.parent / "shared" / "data"))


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
