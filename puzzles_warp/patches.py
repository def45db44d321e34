"""Ordered overlapping patches (paper 3.1, "Patch generation"), vectorised over clips.

Convention:
    Boxes are ``(u1, v1, u2, v2)`` edges in continuous pixel coordinates of the source frame (pixel
    ``j`` covers ``[j - 0.5, j + 0.5]``, so a frame of width W spans ``[-0.5, W - 0.5]``). Every box
    has the output aspect ratio ``W' / H'`` and lies inside its frame.

View 0 is placed freely; view m >= 1 must overlap at least one earlier box with an IoU in a range
that moves linearly from ``iou_first`` (m = 1) to ``iou_last`` (m = M - 1). Candidates of all clips
are drawn at once (``box_candidates`` per view, counter-based random numbers) and scored by IoU and
by their fraction of valid depth (summed-area tables) in one kernel launch
(:mod:`puzzles_warp.kernels.boxes`, a thread per clip; its NumPy twin loops over the M views).
"""

from __future__ import annotations

from dataclasses import dataclass

import functools

import numpy as np

from . import rng
from .camera import readonly
from .kernels.boxes import box_iou_reference as iou
from .kernels.boxes import box_valid_fraction_reference as box_valid_fraction
from .kernels.boxes import choose_boxes, choose_boxes_reference
from .params import ClipParams

__all__ = ["Boxes", "box_valid_fraction", "iou", "iou_schedule", "sample_boxes", "valid_sat"]


@dataclass
class Boxes:
    """Boxes of B clips x M views and how they were chosen.

    Attributes:
        boxes: ``[B, M, 4]`` float64 ``(u1, v1, u2, v2)``.
        ref: ``[B, M]`` int, the earlier view whose IoU satisfied the schedule (-1 for view 0).
        iou: ``[B, M]`` IoU with ``ref`` (1 for view 0 by definition).
        iou_range: ``[M, 2]`` the scheduled IoU range of each view.
        iou_ok: ``[B, M]`` bool, whether the IoU lies in the scheduled range.
        valid_fraction: ``[B, M]`` fraction of pixels with valid depth inside the box.
    """

    boxes: np.ndarray
    ref: np.ndarray
    iou: np.ndarray
    iou_range: np.ndarray
    iou_ok: np.ndarray
    valid_fraction: np.ndarray


def valid_sat(valid: np.ndarray) -> np.ndarray:
    """Summed-area table ``[H + 1, W + 1]`` (int64) of a valid mask ``[H, W]``."""
    sat = np.zeros((valid.shape[0] + 1, valid.shape[1] + 1), dtype=np.int64)
    sat[1:, 1:] = np.cumsum(np.cumsum(valid.astype(np.int64), axis=0), axis=1)
    return sat


def iou_schedule(params: ClipParams, num_views: int) -> np.ndarray:
    """Scheduled IoU range ``[M, 2]`` per view (row 0 unused: view 0 has no earlier box)."""
    # Built once per (ranges, views) and copied out: its loop costs ~60 us (dev box), a copy ~1.
    return _iou_schedule(tuple(params.iou_first), tuple(params.iou_last), num_views).copy()


@functools.lru_cache(maxsize=256, typed=True)  # (typed: a float 8.0 still raises, not hits 8's entry)
def _iou_schedule(first: tuple, last: tuple, num_views: int) -> np.ndarray:
    out = np.zeros((num_views, 2))
    lo = np.array(first, dtype=np.float64)
    hi = np.array(last, dtype=np.float64)
    for m in range(1, num_views):
        t = 0.0 if num_views <= 2 else (m - 1) / (num_views - 2)
        out[m] = (1 - t) * lo + t * hi
    out[0] = (1.0, 1.0)
    return readonly(out)


def sample_boxes(
    view_keys: np.ndarray,
    frame_hw: np.ndarray,
    sats: np.ndarray | list[np.ndarray],
    frame_of_clip: np.ndarray,
    params: ClipParams,
    *,
    reference: bool = False,
) -> Boxes:
    """Draw the ordered boxes of B clips: the views' random numbers here, the choice by
    :func:`puzzles_warp.kernels.boxes.choose_boxes` (one CPU launch for the batch), or by its NumPy
    twin with ``reference=True`` (same boxes, within rounding of exp and log).

    Args:
        view_keys: ``[B, M]`` uint64 random keys (``rng.view_keys``).
        frame_hw: ``[B, 2]`` source height and width of each clip's frame.
        sats: summed-area tables of the valid masks of the frames, ``[N, H + 1, W + 1]`` (frames of
            one size; a list of such tables is stacked).
        frame_of_clip: ``[B]`` index into ``sats`` of each clip's frame.
        params: clip parameters (``resolution``, ``box_scale``, IoU schedule, candidates).
    """
    B, M = view_keys.shape
    K = params.box_candidates
    Hout, Wout = params.resolution
    schedule = iou_schedule(params, M)
    # Every random number of every view at once ([B, M, K] each).
    U = rng.uniforms(view_keys, (rng.BOX_SCALE, rng.BOX_POS_X, rng.BOX_POS_Y, rng.BOX_REF), K)
    choose = choose_boxes_reference if reference else choose_boxes
    boxes, ref, ious, ok, vfrac = choose(
        *U, np.asarray(frame_hw), np.asarray(sats), np.asarray(frame_of_clip), schedule,
        aspect=Wout / Hout, box_scale=params.box_scale, min_valid_fraction=params.min_valid_fraction,
    )
    return Boxes(boxes=boxes, ref=ref, iou=ious, iou_range=schedule, iou_ok=ok, valid_fraction=vfrac)
