"""Patch calibration (paper 3.1): varying intrinsics (exact crop) and fixed intrinsics (solved pose).

Convention:
    OpenCV pinhole; pixel centres at integer coordinates; poses camera-to-world; boxes are edges in
    source pixel coordinates (see :mod:`puzzles_warp.patches`).

Fixed intrinsics: ``K' = [[kappa fx, 0, (W'-1)/2], [0, kappa fy, (H'-1)/2], [0, 0, 1]]`` (principal
point at the image centre under the pixel-centre convention, focal fixed for the whole clip). The
paper solves the pose with PnP-RANSAC on the patch's points and keeps the old camera's depth, which
leaves the view centimetres off. We construct the pose instead: the camera turns about its centre
so that its optical axis passes through the patch centre (the rotation a PnP on the patch finds,
since a crop has no parallax with its source), then dollies along that axis until the patch's
median depth is seen at the patch's scale (zoom in/out as real camera motion under a fixed focal).
Without dolly the view is the rotation's homography of the source (exact); with it the view is
rendered from the pose, so its depth is what that camera sees: consistent either way.
"""

from __future__ import annotations

import numpy as np

from .camera import Z_AXIS, make_pose, masked_median, pixel_rays, rotation_between
from .params import ClipParams

MIN_POSE_POINTS = 6
"""Fewest valid patch samples for a fixed-intrinsics pose or a rotation (median depth, centroid)."""


def focal_scale(params: ClipParams, ref_box_width: np.ndarray) -> np.ndarray:
    """Focal multiple ``kappa`` of fixed-intrinsics views.

    Args:
        params: ``fixed_focal_scale`` (``None``: automatic).
        ref_box_width: ``[...]`` width in source pixels of each clip's first box. Automatic kappa
            is ``W' / ref_box_width``: the clip's first view sees its box at the box's own scale, so
            it needs no dolly, and later views dolly in or out as their boxes shrink or grow.
    """
    if params.fixed_focal_scale is not None:
        return np.full(np.shape(ref_box_width), float(params.fixed_focal_scale))
    return params.resolution[1] / np.asarray(ref_box_width, np.float64)


def fixed_intrinsics(K_src: np.ndarray, kappa: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """``[..., 3, 3]`` fixed intrinsics: source focal times ``kappa``, principal point at the centre."""
    Hout, Wout = out_hw
    K = np.zeros(np.shape(kappa) + (3, 3))
    K[..., 0, 0] = np.asarray(K_src)[..., 0, 0] * kappa
    K[..., 1, 1] = np.asarray(K_src)[..., 1, 1] * kappa
    K[..., 0, 2] = (Wout - 1) / 2
    K[..., 1, 2] = (Hout - 1) / 2
    K[..., 2, 2] = 1
    return K


def fixed_pose(
    K_src: np.ndarray,
    pose_src: np.ndarray,
    boxes: np.ndarray,
    K_fixed: np.ndarray,
    sample_rays: np.ndarray,
    sample_depth: np.ndarray,
    sample_valid: np.ndarray,
    out_hw: tuple[int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Camera-to-world poses ``[V, 4, 4]`` of fixed-intrinsics views and their dolly ``[V]``.

    Args:
        K_src: ``[V, 3, 3]`` source intrinsics; pose_src: ``[V, 4, 4]`` source poses.
        boxes: ``[V, 4]`` patch boxes (edges, source pixels).
        K_fixed: ``[V, 3, 3]`` the fixed intrinsics.
        sample_rays: ``[V, N, 3]`` source-camera rays (unit z) of the patch's sample pixels;
        sample_depth: ``[V, N]`` their depths; sample_valid: ``[V, N]`` bool.
        out_hw: output size.

    Returns:
        ``(pose, dolly)``: the turned and dollied poses, and the signed dolly along the new optical
        axis (positive: forward). With crop focal ``f_c`` and fixed focal ``f_k``, a plane at depth
        ``z`` along the axis keeps its image scale when the camera moves by ``z (1 - f_k / f_c)``;
        ``z`` is the median depth of the patch's valid samples along the new axis.
    """
    # The crop focal fx' = crop_intrinsics(K_src, boxes, out_hw)[:, 0, 0], computed as it computes it
    # (the one entry of the crop used here).
    b = np.asarray(boxes, np.float64)
    fc = np.asarray(K_src, np.float64)[..., 0, 0] * (out_hw[1] / (b[..., 2] - b[..., 0]))
    uc = 0.5 * (boxes[:, 0] + boxes[:, 2])
    vc = 0.5 * (boxes[:, 1] + boxes[:, 3])
    centre_ray = pixel_rays(K_src, uc, vc)
    # (The optical axis given once: rotation_between broadcasts it against the rays.)
    R_face = rotation_between(Z_AXIS, centre_ray)
    axis_cam = R_face[:, :, 2]  # new optical axis in the source camera frame
    X = sample_rays * sample_depth[..., None]
    along = np.matmul(X, axis_cam[:, :, None])[..., 0]
    z_med = masked_median(along, sample_valid)
    z_med = np.where(np.isfinite(z_med), z_med, 1.0)
    dolly = z_med * (1.0 - K_fixed[:, 0, 0] / fc)
    R_src = pose_src[:, :3, :3]
    R_new = R_src @ R_face
    t_new = pose_src[:, :3, 3] + R_new[:, :, 2] * dolly[:, None]
    return make_pose(R_new, t_new), dolly
