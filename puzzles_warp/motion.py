"""Camera motion augmentation: centroid rotation candidates (paper eqs. 4-6) and their choice.

Convention:
    Poses are camera-to-world. A rotation ``R`` about the patch centroid ``c`` is the world transform
    ``T_rot = [[R, c - R c], [0, 1]]``; the rotated camera is ``T_rot @ T_c2w`` (the paper's
    ``T'_w2c = (T_rot T_c2w)^-1``). The centroid keeps its camera coordinates, so it stays at the same
    pixel while the camera orbits it.
"""

from __future__ import annotations

import numpy as np

from . import rng
from .camera import make_pose, rodrigues
from .params import ClipParams


def sample_rotations(view_keys: np.ndarray, params: ClipParams) -> tuple[np.ndarray, np.ndarray]:
    """Candidate axes ``[..., C, 3]`` and angles ``[..., C]`` (radians) per view key.

    ``theta ~ U(theta_min, theta_max) + N(0, sigma^2)`` (degrees), axis ``n ~ N(0, I)`` normalised.
    """
    C = params.rotation_candidates
    lo, hi = params.theta_range_deg
    # The streams of rng.uniform(ROT_ANGLE_U), rng.normal(ROT_ANGLE_N1) and rng.unit_vectors(ROT_AXIS)
    # drawn in one call (the same numbers: a stream's numbers do not depend on what else is drawn).
    u = rng.uniforms(view_keys, (rng.ROT_ANGLE_U, *rng.normal_streams(rng.ROT_ANGLE_N1),
                                 *rng.unit_vector_streams(rng.ROT_AXIS)), C)
    g = rng.box_muller(u[1], u[2])
    theta = lo + (hi - lo) * u[0] + params.theta_sigma_deg * g
    axes = rng.unit_vectors_from(u[3:])
    return axes, np.radians(theta)


def centroid_rotation(pose: np.ndarray, centroid: np.ndarray, axes: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotated camera-to-world poses ``[..., C, 4, 4]`` (paper eqs. 5-6).

    Args:
        pose: ``[..., 4, 4]`` camera-to-world poses of the views.
        centroid: ``[..., 3]`` world centroids of the views' patch points.
        axes: ``[..., C, 3]`` unit axes; angles: ``[..., C]`` radians.
    """
    R = rodrigues(axes, angles)  # [..., C, 3, 3]
    c = np.asarray(centroid, np.float64)[..., None, :]
    t = c - np.einsum("...ij,...j->...i", R, c)
    T_rot = make_pose(R, t)
    return T_rot @ np.asarray(pose, np.float64)[..., None, :, :]


def choose_candidate(front: np.ndarray, img: np.ndarray, params: ClipParams) -> tuple[np.ndarray, np.ndarray]:
    """Best passing candidate per view: ``(index [...] (-1 when none passes), passes [..., C])``.

    A candidate passes with ``FrontCov >= min_front_cov`` and ``ImgCov >= min_img_cov``; among those
    the one maximising ``min(FrontCov, ImgCov)`` wins (both high, as the paper asks), ties to the
    earlier candidate.
    """
    passes = (front >= params.min_front_cov) & (img >= params.min_img_cov)
    score = np.where(passes, np.minimum(front, img), -1.0)
    best = score.argmax(axis=-1)
    if passes.ndim == 2:  # (views x candidates, the pipeline's case: plain indexing)
        any_pass = passes[np.arange(len(passes)), best]
    else:
        any_pass = np.take_along_axis(passes, best[..., None], axis=-1)[..., 0]
    return np.where(any_pass, best, -1), passes
