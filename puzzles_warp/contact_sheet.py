"""Contact sheet of a clip: the source frames with the boxes drawn in clip order, then the views.

Each view tile shows its colour image over its depth (turbo colour map, black = invalid), with a
label: view index, calibration mode (V varying / F fixed), and ``R<angle>`` in a red frame for
views with a centroid rotation.
"""

from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from .types import Clip, Frame

_PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48), (145, 30, 180),
            (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212), (0, 128, 128), (170, 110, 40)]


def _colour(i: int) -> tuple[int, int, int]:
    return _PALETTE[i % len(_PALETTE)]


def depth_to_rgb(depth: np.ndarray) -> np.ndarray:
    """Turbo colour map of the valid depth range (2nd to 98th percentile), black where invalid."""
    valid = depth > 0
    out = np.zeros(depth.shape + (3,), np.uint8)
    if not valid.any():
        return out
    lo, hi = np.percentile(depth[valid], [2, 98])
    scaled = np.clip((depth - lo) / max(hi - lo, 1e-9), 0, 1)
    bgr = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    out[valid] = bgr[..., ::-1][valid]
    return out


def _label(img: np.ndarray, text: str, colour=(255, 255, 255)) -> None:
    scale = max(0.35, img.shape[1] / 400)
    th = max(1, int(round(scale * 2)))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, th)
    cv2.rectangle(img, (0, 0), (w + 6, h + base + 6), (0, 0, 0), -1)
    cv2.putText(img, text, (3, h + 3), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, th, cv2.LINE_AA)


def contact_sheet(clip: Clip, sources: Sequence[Frame] | None = None, *, tile_width: int = 224, columns: int = 8,
                  max_source_side: int = 640) -> np.ndarray:
    """Render the sheet as an RGB uint8 image.

    Its size is bounded whatever the clip's shapes: a view fits a ``tile_width`` square (a tall,
    thin view of 1024x1 was ~230,000 rows tall at a fixed tile width, gigabytes to draw), and a
    source frame is scaled down to ``max_source_side`` (a 640x480 frame is drawn as it is).

    Args:
        clip: the clip (its views' ``meta`` give source frame, box and rotation).
        sources: the clip's source frames (drawn with the boxes), or None to show the views only.
        tile_width: the longer side of each view tile, in pixels.
        columns: views per row.
        max_source_side: the longest side a source frame is drawn at.
    """
    views = clip.views
    rows = []
    if sources:
        srcs = []
        for si, f in enumerate(sources):
            s = min(1.0, max_source_side / max(f.height, f.width))
            if s < 1.0:
                size = (max(1, int(round(f.width * s))), max(1, int(round(f.height * s))))
                img = np.ascontiguousarray(cv2.resize(f.rgb, size, interpolation=cv2.INTER_AREA))
            else:
                img = np.ascontiguousarray(f.rgb.copy())
            for i, v in enumerate(views):
                if v.meta.get("source_frame") != si or "box" not in v.meta:
                    continue
                # Box edges in continuous pixels (pixel j spans [j - 0.5, j + 0.5]), then scaled.
                u1, v1, u2, v2 = ((c + 0.5) * s - 0.5 for c in v.meta["box"])
                th = max(1, img.shape[1] // 300)
                cv2.rectangle(img, (int(round(u1)), int(round(v1))), (int(round(u2)), int(round(v2))), _colour(i), th)
                cv2.putText(img, str(i), (int(u1) + 3, int(v1) + 16 * th), cv2.FONT_HERSHEY_SIMPLEX, 0.5 * th, _colour(i), th)
            _label(img, f"source {si}")
            srcs.append(img)
        h = max(s.shape[0] for s in srcs)
        srcs = [cv2.copyMakeBorder(s, 0, h - s.shape[0], 0, 4, cv2.BORDER_CONSTANT, value=(0, 0, 0)) for s in srcs]
        rows.append(np.concatenate(srcs, axis=1))
    tiles = []
    for i, v in enumerate(views):
        scale = tile_width / max(v.height, v.width, 1)
        tw, th = max(1, int(round(v.width * scale))), max(1, int(round(v.height * scale)))
        rgb = cv2.resize(v.rgb, (tw, th), interpolation=cv2.INTER_AREA)
        dep = cv2.resize(depth_to_rgb(v.depth), (tw, th), interpolation=cv2.INTER_NEAREST)
        tile = np.ascontiguousarray(np.concatenate([rgb, dep], axis=0))
        rot = v.meta.get("rotation")
        text = f"{i} {'F' if v.meta.get('calibration') == 'fixed' else 'V'}"
        if rot:
            text += f" R{rot['angle_deg']:.0f}"
        _label(tile, text, (255, 80, 80) if rot else (255, 255, 255))
        frame_colour = (255, 0, 0) if rot else _colour(i)
        tile = cv2.copyMakeBorder(tile, 3, 3, 3, 3, cv2.BORDER_CONSTANT, value=frame_colour)
        tiles.append(tile)
    if tiles:
        th = max(t.shape[0] for t in tiles)
        tw = max(t.shape[1] for t in tiles)
        tiles = [cv2.copyMakeBorder(t, 0, th - t.shape[0], 0, tw - t.shape[1], cv2.BORDER_CONSTANT, value=(0, 0, 0)) for t in tiles]
        while len(tiles) % columns and len(tiles) > columns:
            tiles.append(np.zeros_like(tiles[0]))
        cols = min(columns, len(tiles))
        for r in range(0, len(tiles), cols):
            rows.append(np.concatenate(tiles[r:r + cols], axis=1))
    if not rows:
        return np.zeros((1, 1, 3), np.uint8)
    width = max(r.shape[1] for r in rows)
    rows = [cv2.copyMakeBorder(r, 0, 4, 0, width - r.shape[1], cv2.BORDER_CONSTANT, value=(0, 0, 0)) for r in rows]
    return np.concatenate(rows, axis=0)


def encode_png(image: np.ndarray) -> bytes:
    """PNG bytes of an RGB uint8 image."""
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(image[..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()
