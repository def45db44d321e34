"""Contact sheet (puzzles_warp.contact_sheet): layout size, content, PNG encoding."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from puzzles_warp.contact_sheet import contact_sheet, depth_to_rgb, encode_png
from puzzles_warp.types import Clip, Frame, View

SRC_HW = (60, 80)
VIEW_HW = (32, 48)


def sources(rng, n=2) -> list[Frame]:
    return [Frame(rgb=rng.integers(0, 256, SRC_HW + (3,), dtype=np.uint8),
                  depth=rng.uniform(0.5, 3, SRC_HW).astype(np.float32), K=np.eye(3)) for _ in range(n)]


def clip_of(rng, M, rotated=(), n_src=2) -> Clip:
    views = []
    for i in range(M):
        depth = rng.uniform(0.5, 3, VIEW_HW).astype(np.float32)
        depth[:4] = 0
        views.append(View(
            rgb=rng.integers(0, 256, VIEW_HW + (3,), dtype=np.uint8), depth=depth, valid=depth > 0,
            K=np.eye(3, dtype=np.float32), camera_pose=np.eye(4, dtype=np.float32),
            meta={"source_frame": i % n_src, "box": [5.0 + i, 4.0, 53.0 + i, 36.0],
                  "calibration": "fixed" if i % 2 else "varying",
                  "rotation": {"angle_deg": 42.0} if i in rotated else None},
        ))
    return Clip(views=views, meta={})


def expected_size(M, n_src, tile_width=224, columns=8):
    th = round(tile_width * VIEW_HW[0] / VIEW_HW[1])
    tile_h, tile_w = 2 * th + 6, tile_width + 6  # colour over depth, 3 px frame
    cols = min(columns, M)
    rows = -(-M // cols)
    width = max(n_src * (SRC_HW[1] + 4), cols * tile_w)
    height = (SRC_HW[0] + 4 if n_src else 0) + rows * (tile_h + 4)
    return height, width


@pytest.mark.parametrize("M, n_src, tile_width, columns", [(3, 2, 224, 8), (10, 1, 64, 4), (8, 0, 100, 8), (1, 2, 16, 8)])
def test_sheet_size_and_dtype(rng, M, n_src, tile_width, columns):
    clip = clip_of(rng, M, n_src=max(n_src, 1))
    srcs = sources(rng, n_src) if n_src else None
    sheet = contact_sheet(clip, srcs, tile_width=tile_width, columns=columns)
    assert sheet.dtype == np.uint8 and sheet.ndim == 3 and sheet.shape[2] == 3
    assert sheet.shape[:2] == expected_size(M, n_src, tile_width, columns)


def test_sheet_shows_views_and_boxes(rng):
    clip = clip_of(rng, 3, rotated=(2,))
    srcs = sources(rng, 2)
    sheet = contact_sheet(clip, srcs)
    # Source row: the source frame with its boxes drawn (pixels changed along box edges only).
    src0 = sheet[:SRC_HW[0], :SRC_HW[1]]
    changed = np.any(src0 != srcs[0].rgb, axis=-1)
    assert changed.any()
    assert changed.mean() < 0.5
    # Tile of view 0: its colour image (resized from 48 to 224 wide) below the label, framed.
    y0 = SRC_HW[0] + 4
    th = round(224 * VIEW_HW[0] / VIEW_HW[1])
    tile_rgb = sheet[y0 + 3:y0 + 3 + th, 3:3 + 224]
    ref = cv2.resize(clip.views[0].rgb, (224, th), interpolation=cv2.INTER_AREA)
    lower = slice(th // 2, th)  # below the label box
    assert np.mean(np.abs(tile_rgb[lower].astype(int) - ref[lower].astype(int))) < 1.0
    # Its depth half (nearest-neighbour resized, 32 -> 149 rows) is black where the depth is invalid:
    # source rows 0-3 become output rows 0-18; below, the turbo map is never black.
    dep = sheet[y0 + 3 + th:y0 + 3 + 2 * th, 3:3 + 224]
    assert np.all(dep[:18] == 0)
    assert np.all(dep[20:].astype(int).sum(-1) > 0)
    # A rotated view is framed in red.
    x2 = 2 * 230
    assert tuple(sheet[y0, x2 + 100]) == (255, 0, 0)
    assert tuple(sheet[y0, 100]) != (255, 0, 0)


def test_depth_to_rgb():
    d = np.linspace(0, 5, 100, dtype=np.float32).reshape(10, 10)
    d[0, :3] = 0
    img = depth_to_rgb(d)
    assert img.shape == (10, 10, 3) and img.dtype == np.uint8
    assert np.all(img[0, :3] == 0) and np.all(img.reshape(-1, 3)[3:].sum(-1) > 0)
    assert not depth_to_rgb(np.zeros((4, 4), np.float32)).any()
    assert depth_to_rgb(np.full((3, 3), 2.0, np.float32)).shape == (3, 3, 3)  # constant depth: no division by 0


def test_encode_png_round_trip(rng):
    img = contact_sheet(clip_of(rng, 2), sources(rng, 2), tile_width=64)
    data = encode_png(img)
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    back = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]
    np.testing.assert_array_equal(back, img)


def test_sheet_of_pipeline_clip():
    """A real clip (decoded from the wire, metadata from JSON) renders without its sources too."""
    from puzzles_warp.codec import decode_clip, encode_clip
    from puzzles_warp.params import ClipParams
    from puzzles_warp.pipeline import Augmentor
    from puzzles_warp.samples import sample_frames

    frames = sample_frames(1, 60, 80)
    clip = Augmentor("cpu").image_to_clip(frames[0], ClipParams(num_views=3, resolution=(32, 48)), seed=1)
    back = decode_clip(encode_clip(clip))
    a = contact_sheet(back, frames, tile_width=96)
    assert a.shape[:2] == (60 + 4 + (2 * 64 + 6 + 4), max(84, 3 * 102))
    b = contact_sheet(back, None, tile_width=96)
    assert b.shape[:2] == (2 * 64 + 6 + 4, 3 * 102)
    np.testing.assert_array_equal(a[64:], b)


@pytest.mark.parametrize("view_hw", [(1024, 1), (1, 1024), (2048, 3), (1, 1)])
def test_sheet_size_is_bounded_for_thin_views(rng, view_hw):
    # At a fixed tile width, a 1024x1 view made a tile ~230,000 rows tall (gigabytes to draw and
    # encode for a request of a few kilobytes); a view now fits a tile_width square.
    depth = rng.uniform(0.5, 3, view_hw).astype(np.float32)
    views = [View(rgb=rng.integers(0, 256, view_hw + (3,), dtype=np.uint8), depth=depth, valid=depth > 0,
                  K=np.eye(3, dtype=np.float32), camera_pose=np.eye(4, dtype=np.float32), meta={}) for _ in range(3)]
    sheet = contact_sheet(Clip(views=views, meta={}), tile_width=64)
    assert sheet.shape[0] <= 2 * 64 + 6 + 4 and sheet.shape[1] <= 3 * (64 + 6)


def test_large_sources_are_drawn_scaled_with_their_boxes(rng):
    H, W = 1200, 1600
    src = Frame(rgb=np.full((H, W, 3), 128, np.uint8), depth=np.ones((H, W), np.float32), K=np.eye(3))
    clip = clip_of(rng, 1, n_src=1)
    clip.views[0].meta["box"] = [399.5, 299.5, 1199.5, 899.5]  # the middle half of the frame
    sheet = contact_sheet(clip, [src], max_source_side=400)
    row = sheet[:300, :400]  # scaled by 1/4: 400x300
    drawn = np.any(row != 128, axis=-1)
    drawn[:40, :200] = False  # (the "source 0" label)
    ys, xs = np.nonzero(drawn)
    # The box's edges land on the scaled box: (c + 0.5) / 4 - 0.5 = 99.5 .. 299.5 and 74.5 .. 224.5.
    assert abs(xs.min() - 99.5) <= 2 and abs(xs.max() - 299.5) <= 2
    assert abs(ys.min() - 74.5) <= 2 and abs(ys.max() - 224.5) <= 2
    assert sheet.shape[1] < W
