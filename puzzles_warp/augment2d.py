"""2D augmentation (paper appendix) that keeps every view consistent.

The paper warps image and point map with RandomAffine / RandomPerspective and leaves the camera as
it was, so the depth no longer matches the pose. We express each warp as a change of camera that
produces the same image motion, and then render (or resample) the view from the changed camera:

* in-plane rotation by ``alpha`` about the image centre -> camera roll: the pose gains ``Rz(alpha)``
  (a rotation about the optical axis) and the principal point moves so the rotation is about the
  image centre;
* scale ``s`` -> focal lengths times ``s`` (about the image centre);
* shift ``t`` (pixels) -> principal point moved by ``t``;
* perspective -> a small camera rotation about an axis in the image plane (its homography is a
  perspective warp), with the principal point moved so the image centre stays put.

Convention:
    For square pixels (``fx = fy``) the resulting image motion is exactly the similarity
    ``x' = s Rz2(-alpha) (x - c0) + c0 + t`` about ``c0 = ((W'-1)/2, (H'-1)/2)``; for ``fx != fy`` it is
    the geometrically exact camera analogue. Poses are camera-to-world.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rng
from .camera import rodrigues
from .params import ClipParams


@dataclass
class Aug2D:
    """Sampled 2D augmentation of V views (identity where a gate is off).

    Attributes:
        affine: ``[V]`` bool, affine applied.
        roll_deg: ``[V]`` in-plane rotation, degrees.
        scale: ``[V]`` zoom factor.
        shift: ``[V, 2]`` pixels.
        perspective: ``[V]`` bool, perspective applied.
        persp_axis: ``[V, 3]`` unit axis in the image plane (z = 0).
        persp_deg: ``[V]`` angle of the perspective rotation, degrees.
        persp_target: ``[V]`` the corner displacement the angle is solved for (relative to the
            half-size; 0 where no perspective): a view whose intrinsics change later is solved
            again for it (:func:`retilt`).
    """

    affine: np.ndarray
    roll_deg: np.ndarray
    scale: np.ndarray
    shift: np.ndarray
    perspective: np.ndarray
    persp_axis: np.ndarray
    persp_deg: np.ndarray
    persp_target: np.ndarray

    def meta(self, i: int) -> dict | None:
        """JSON-ready description of view ``i``'s augmentation, or None when nothing was applied."""
        if not (self.affine[i] or self.perspective[i]):
            return None
        out: dict = {}
        if self.affine[i]:
            out["roll_deg"] = float(self.roll_deg[i])
            out["scale"] = float(self.scale[i])
            out["shift_px"] = [float(self.shift[i, 0]), float(self.shift[i, 1])]
        if self.perspective[i]:
            out["perspective_axis"] = [float(a) for a in self.persp_axis[i]]
            out["perspective_deg"] = float(self.persp_deg[i])
        return out


def sample(view_keys: np.ndarray, params: ClipParams, K_views: np.ndarray | None = None) -> Aug2D:
    """Draw the 2D augmentation of views with keys ``[V]``.

    ``K_views [V, 3, 3]``, the views' intrinsics before the augmentation, solves the perspective
    angles (:func:`retilt`); without it they stay 0 until the caller solves them for the
    intrinsics it applies the augmentation to (the pipeline, whose views may change them).
    """
    Hout, Wout = params.resolution
    V = len(view_keys)
    # The one-number streams in one draw, the two-number streams in another.
    u_gate, u_roll, u_scale, u_persp = rng.uniforms(view_keys, (rng.AFF_GATE, rng.AFF_ROT, rng.AFF_SCALE, rng.PERSP_GATE))
    shift_u, pu = rng.uniforms(view_keys, (rng.AFF_SHIFT, rng.PERSP), 2)
    affine = u_gate < params.affine_prob
    roll = (u_roll * 2 - 1) * params.affine_rotation_deg
    shift = (shift_u * 2 - 1) * params.affine_shift * np.array([Wout, Hout], dtype=np.float64)
    lo, hi = params.affine_scale
    scale = lo + (hi - lo) * u_scale
    perspective = u_persp < params.perspective_prob
    beta = 2 * np.pi * pu[:, 0]
    axis = np.stack([np.cos(beta), np.sin(beta), np.zeros(V)], axis=-1)
    out = Aug2D(
        affine=affine,
        roll_deg=np.where(affine, roll, 0.0),
        scale=np.where(affine, scale, 1.0),
        shift=np.where(affine[:, None], shift, 0.0),
        perspective=perspective,
        persp_axis=axis,
        persp_deg=np.zeros(V),
        persp_target=np.where(perspective, params.perspective_distortion * pu[:, 1], 0.0),
    )
    if K_views is not None:
        retilt(out, np.arange(V), K_views, (Hout, Wout))
    return out


def retilt(aug: Aug2D, idx: np.ndarray, K_views: np.ndarray, out_hw: tuple[int, int]) -> None:
    """Solve the perspective angles of views ``idx`` (in place) for their intrinsics ``K_views
    [len(idx), 3, 3]`` before the augmentation: the corners' motion depends on the focal length
    and principal point, so a view planned again with other intrinsics (a fixed-intrinsics view
    falling back to its crop) has its angle solved again."""
    idx = np.asarray(idx, np.int64)
    p = np.flatnonzero(aug.perspective[idx])
    if not len(p):
        return
    v = idx[p]
    K_aff = _affine_intrinsics(np.asarray(K_views, np.float64)[p], aug.roll_deg[v], aug.scale[v], aug.shift[v], out_hw)
    aug.persp_deg[v] = np.degrees(np.arctan(_tilt_for(K_aff, aug.persp_axis[v], aug.persp_target[v], out_hw)))


# Largest tan of a perspective tilt (26.6 degrees), whatever the distortion asks for.
_MAX_TILT_TAN = 0.5


def _tilt_for(K: np.ndarray, axis: np.ndarray, distortion: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """``tan(phi)`` of the tilt about ``axis`` whose warp moves the image corners as far as
    torchvision's RandomPerspective bound: ``max |dx| / (W'/2), |dy| / (H'/2)`` over the four
    corners equals ``distortion`` (capped at :data:`_MAX_TILT_TAN`).

    The first-order estimate (the far edge shrinks by ``tan(phi) * half / f``) moved the corners
    1.4-2.7x as far at 224x224, so the displacement is measured on a grid of tilts, all in one
    vectorised evaluation, and interpolated (~0.3 ms of planning for a batch's perspective views).
    """
    grid = _TILT_GRID
    n, G = len(K), len(grid)
    d = _corner_displacement(K, axis, np.broadcast_to(grid, (n, G)), out_hw)
    target = np.asarray(distortion, np.float64)
    reached = d >= target[:, None]
    hi = np.where(reached.any(axis=1), np.argmax(reached, axis=1), G - 1)
    rows = np.arange(n)
    t_hi, d_hi = grid[hi], d[rows, hi]
    t_lo = np.where(hi > 0, grid[np.maximum(hi - 1, 0)], 0.0)
    d_lo = np.where(hi > 0, d[rows, np.maximum(hi - 1, 0)], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.clip((target - d_lo) / (d_hi - d_lo), 0.0, 1.0)
    t = np.where(np.isfinite(w), t_lo + w * (t_hi - t_lo), 0.0)
    return np.where(reached.any(axis=1), t, _MAX_TILT_TAN)


# Tilts (tan phi) at which the corner displacement is measured, spacing 1/128: the displacement is
# smooth and close to linear in tan(phi), so interpolating lands within a few hundredths of a pixel
# (one evaluation of many tilts costs less than a second evaluation of one: per-call overhead).
_TILT_GRID = np.linspace(0.0, _MAX_TILT_TAN, 65)[1:]


def _corner_displacement(K: np.ndarray, axis: np.ndarray, tan_phi: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """Largest corner motion of the perspective stage of :func:`apply` (tilt about the in-plane
    ``axis``, principal point recentred), per axis relative to the half-size: ``[N, G]`` for tilts
    ``tan_phi [N, G]`` of views ``K [N, 3, 3]``, ``axis [N, 3]``. The corners under
    ``homography(K, I, _tilted_intrinsics(K, Rp), Rp)`` with ``Rp = rodrigues(axis, phi)``, written
    out elementwise and broadcast over the tilts: it runs on every candidate tilt, and the matrix
    form over ``N * G`` copies took 1.6 ms for 11 views where this takes 0.43 (dev box)."""
    Hout, Wout = out_hw
    K = np.asarray(K, np.float64)
    fx, fy, cx, cy = (np.ascontiguousarray(K[:, i, j])[:, None, None] for i, j in ((0, 0), (1, 1), (0, 2), (1, 2)))
    a1, a2 = (np.ascontiguousarray(axis[:, i], dtype=np.float64)[:, None, None] for i in (0, 1))
    t = np.asarray(tan_phi, np.float64)[..., None]
    c = 1.0 / np.sqrt(1.0 + t * t)
    s = t * c
    k = 1.0 - c
    # Rodrigues' rotation about (a1, a2, 0), as camera.rodrigues builds it.
    R00, R01, R02 = c + k * (a1 * a1), k * (a1 * a2), s * a2
    R10, R11, R12 = R01, c + k * (a2 * a2), -s * a1
    R20, R21, R22 = -s * a2, s * a1, c
    x0, y0 = (Wout - 1) / 2, (Hout - 1) / 2
    p, q = (x0 - cx) / fx, (y0 - cy) / fy
    n0, n1, n2 = R00 * p + R10 * q + R20, R01 * p + R11 * q + R21, R02 * p + R12 * q + R22  # R^T r0
    with np.errstate(divide="ignore", invalid="ignore"):
        cxn = x0 - fx * n0 / n2  # the recentred principal point (see _tilted_intrinsics)
        cyn = y0 - fy * n1 / n2
        X = (_CORNER_U * Wout - 0.5 - cxn) / fx  # the corners' rays after the tilt
        Y = (_CORNER_V * Hout - 0.5 - cyn) / fy
        r0, r1, r2 = R00 * X + R01 * Y + R02, R10 * X + R11 * Y + R12, R20 * X + R21 * Y + R22
        dx = np.abs(fx * r0 / r2 + cx - (_CORNER_U * Wout - 0.5)) / (0.5 * Wout)
        dy = np.abs(fy * r1 / r2 + cy - (_CORNER_V * Hout - 0.5)) / (0.5 * Hout)
        d = np.where(r2 > 0, np.maximum(dx, dy), np.inf).max(axis=-1)
    return np.where(np.isfinite(d), d, np.inf)


_CORNER_U = np.array([0.0, 1.0, 0.0, 1.0])  # (corner + 0.5) / size of the four image corners
_CORNER_V = np.array([0.0, 0.0, 1.0, 1.0])


def _affine_intrinsics(K: np.ndarray, roll_deg: np.ndarray, scale: np.ndarray, shift: np.ndarray,
                       out_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics after the affine stage of :func:`apply` (roll about the image centre, zoom, shift)."""
    Hout, Wout = out_hw
    K = np.array(K, np.float64)
    c0 = np.array([(Wout - 1) / 2, (Hout - 1) / 2])
    a = np.radians(roll_deg)
    Rz = rodrigues(np.broadcast_to([0.0, 0.0, 1.0], (len(a), 3)), a)
    R2t = np.swapaxes(Rz[:, :2, :2], -1, -2)
    s = np.asarray(scale, np.float64)[:, None]
    K[:, :2, 2] = s * np.einsum("vij,vj->vi", R2t, K[:, :2, 2] - c0) + c0 + shift
    K[:, 0, 0] *= scale
    K[:, 1, 1] *= scale
    return K


def _tilted_intrinsics(K: np.ndarray, Rp: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """``K`` with the principal point moved so that the ray through the image centre before the
    tilt ``Rp`` still lands on the image centre after it."""
    Hout, Wout = out_hw
    K = np.array(K, np.float64)
    c0 = np.array([(Wout - 1) / 2, (Hout - 1) / 2])
    r0 = np.stack([(c0[0] - K[:, 0, 2]) / K[:, 0, 0], (c0[1] - K[:, 1, 2]) / K[:, 1, 1], np.ones(len(K))], -1)
    r0_new = np.einsum("vji,vj->vi", Rp, r0)  # Rp^T r0: the old ray in the new camera frame
    with np.errstate(divide="ignore", invalid="ignore"):
        x_new = K[:, 0, 0] * r0_new[:, 0] / r0_new[:, 2] + K[:, 0, 2]
        y_new = K[:, 1, 1] * r0_new[:, 1] / r0_new[:, 2] + K[:, 1, 2]
    K[:, 0, 2] += c0[0] - x_new
    K[:, 1, 2] += c0[1] - y_new
    return K


def apply(K: np.ndarray, pose: np.ndarray, aug: Aug2D, out_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """New ``(K [V, 3, 3], pose [V, 4, 4])`` realising ``aug`` on views ``(K, pose)`` (camera-to-world)."""
    pose = np.asarray(pose, np.float64).copy()
    # Roll about the optical axis: new camera axes = old axes rotated by Rz(alpha).
    a = np.radians(aug.roll_deg)
    Rz = rodrigues(np.broadcast_to([0.0, 0.0, 1.0], (len(a), 3)), a)
    K = _affine_intrinsics(K, aug.roll_deg, aug.scale, aug.shift, out_hw)
    pose[:, :3, :3] = pose[:, :3, :3] @ Rz
    # Perspective: rotate about an in-plane axis, then move the principal point so that the ray
    # through the image centre before the rotation still lands on the image centre.
    Rp = rodrigues(aug.persp_axis, np.radians(aug.persp_deg))
    K = _tilted_intrinsics(K, Rp, out_hw)
    pose[:, :3, :3] = pose[:, :3, :3] @ Rp
    return K, pose
