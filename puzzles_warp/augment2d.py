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

import functools
from dataclasses import dataclass

import numpy as np

from . import rng
from .camera import Z_AXIS, readonly, rodrigues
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
    axis = np.empty((V, 3))  # (np.stack([cos, sin, 0], -1), without np.stack's wrapper)
    axis[:, 0] = np.cos(beta)
    axis[:, 1] = np.sin(beta)
    axis[:, 2] = 0.0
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
    # (The grid as one row, its rotation terms computed once: broadcast over the views, the same numbers.)
    d = _corner_displacement_of(K, axis, _TILT_GRID_TERMS, out_hw)
    target = np.asarray(distortion, np.float64)
    reached = d >= target[:, None]
    any_reached = reached.any(axis=1)
    hi = np.where(any_reached, reached.argmax(axis=1), G - 1)
    rows = np.arange(n)
    t_hi, d_hi = grid[hi], d[rows, hi]
    below, above = np.maximum(hi - 1, 0), hi > 0
    t_lo = np.where(above, grid[below], 0.0)
    d_lo = np.where(above, d[rows, below], 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = ((target - d_lo) / (d_hi - d_lo)).clip(0.0, 1.0)
    t = np.where(np.isfinite(w), t_lo + w * (t_hi - t_lo), 0.0)
    return np.where(any_reached, t, _MAX_TILT_TAN)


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
    return _corner_displacement_of(K, axis, _tilt_terms(tan_phi), out_hw)


def _tilt_terms(tan_phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(cos, sin, 1 - cos, -sin)`` of tilts ``tan_phi`` (Rodrigues' terms of :func:`_corner_displacement`)."""
    t = np.asarray(tan_phi, np.float64)
    c = 1.0 / np.sqrt(1.0 + t * t)
    s = t * c
    return c, s, 1.0 - c, -s


def _corner_displacement_of(K: np.ndarray, axis: np.ndarray, terms: tuple, out_hw: tuple[int, int]) -> np.ndarray:
    """:func:`_corner_displacement` from the tilts' ``_tilt_terms`` (``[N, G]``, or ``[1, G]`` for all views)."""
    Hout, Wout = out_hw
    K = np.asarray(K, np.float64)
    fx, fy, cx, cy = K[:, 0, 0, None], K[:, 1, 1, None], K[:, 0, 2, None], K[:, 1, 2, None]  # [N, 1]
    axis = np.asarray(axis, np.float64)
    a1, a2 = axis[:, 0, None], axis[:, 1, None]
    c, s, k, minus_s = terms
    # Rodrigues' rotation about (a1, a2, 0), as camera.rodrigues builds it.
    R00, R01, R02 = c + k * (a1 * a1), k * (a1 * a2), s * a2
    R10, R11, R12 = R01, c + k * (a2 * a2), minus_s * a1
    R20, R21, R22 = minus_s * a2, s * a1, c
    x0, y0 = (Wout - 1) / 2, (Hout - 1) / 2
    p, q = (x0 - cx) / fx, (y0 - cy) / fy
    n0, n1, n2 = R00 * p + R10 * q + R20, R01 * p + R11 * q + R21, R02 * p + R12 * q + R22  # R^T r0
    # The four corners on a leading axis ([4, N, G] below): every operation then runs over the
    # contiguous N x G tilts, not over a trailing axis of 4 (the same numbers, several times faster).
    corner_u, corner_v = _corner_centres(Hout, Wout)
    with np.errstate(divide="ignore", invalid="ignore"):
        cxn = x0 - fx * n0 / n2  # the recentred principal point (see _tilted_intrinsics)
        cyn = y0 - fy * n1 / n2
        X = (corner_u - cxn) / fx  # the corners' rays after the tilt
        Y = (corner_v - cyn) / fy
        r0, r1, r2 = R00 * X + R01 * Y + R02, R10 * X + R11 * Y + R12, R20 * X + R21 * Y + R22
        dx = np.abs(fx * r0 / r2 + cx - corner_u) / (0.5 * Wout)
        dy = np.abs(fy * r1 / r2 + cy - corner_v) / (0.5 * Hout)
        d = np.where(r2 > 0, np.maximum(dx, dy), np.inf).max(axis=0)
    return np.where(np.isfinite(d), d, np.inf)


_CORNER_U = np.array([0.0, 1.0, 0.0, 1.0])  # (corner + 0.5) / size of the four image corners
_CORNER_V = np.array([0.0, 0.0, 1.0, 1.0])
_TILT_GRID_TERMS = tuple(readonly(a) for a in _tilt_terms(_TILT_GRID[None]))


@functools.lru_cache(maxsize=64)
def _corner_centres(Hout: int, Wout: int) -> tuple[np.ndarray, np.ndarray]:
    """The four corners' pixel centres ``(u [4, 1, 1], v [4, 1, 1])`` of an output size (built once a
    size, read-only)."""
    return (readonly((_CORNER_U * Wout - 0.5)[:, None, None]), readonly((_CORNER_V * Hout - 0.5)[:, None, None]))


def _affine_intrinsics(K: np.ndarray, roll_deg: np.ndarray, scale: np.ndarray, shift: np.ndarray,
                       out_hw: tuple[int, int]) -> np.ndarray:
    """Intrinsics after the affine stage of :func:`apply` (roll about the image centre, zoom, shift)."""
    return _affine_with_roll(K, _rolls(roll_deg), scale, shift, out_hw)


def _rolls(roll_deg: np.ndarray) -> np.ndarray:
    """Rotations ``[V, 3, 3]`` about the optical axis by ``roll_deg [V]``: ``rodrigues`` of the z axis
    given once (it broadcasts against the angles: the same matrices as from ``V`` copies of it)."""
    return rodrigues(Z_AXIS, np.radians(roll_deg))


def _centre(out_hw: tuple[int, int]) -> np.ndarray:
    """Image centre ``((W'-1)/2, (H'-1)/2)`` of an output size (read-only, built once a size)."""
    return _centre_of(*out_hw)


@functools.lru_cache(maxsize=64)
def _centre_of(Hout: int, Wout: int) -> np.ndarray:
    return readonly(np.array([(Wout - 1) / 2, (Hout - 1) / 2]))


def _affine_with_roll(K: np.ndarray, Rz: np.ndarray, scale: np.ndarray, shift: np.ndarray,
                      out_hw: tuple[int, int]) -> np.ndarray:
    """:func:`_affine_intrinsics` with the roll rotations ``Rz = _rolls(roll_deg)`` given."""
    K = np.array(K, np.float64)
    c0 = _centre(out_hw)
    R2t = np.swapaxes(Rz[:, :2, :2], -1, -2)
    s = np.asarray(scale, np.float64)[:, None]
    K[:, :2, 2] = s * np.einsum("vij,vj->vi", R2t, K[:, :2, 2] - c0) + c0 + shift
    K[:, 0, 0] *= scale
    K[:, 1, 1] *= scale
    return K


def _tilted_intrinsics(K: np.ndarray, Rp: np.ndarray, out_hw: tuple[int, int]) -> np.ndarray:
    """``K`` with the principal point moved so that the ray through the image centre before the
    tilt ``Rp`` still lands on the image centre after it."""
    K = np.array(K, np.float64)
    c0 = _centre(out_hw)
    r0 = np.empty((len(K), 3))  # (np.stack of the three coordinates, without its wrapper)
    r0[:, 0] = (c0[0] - K[:, 0, 2]) / K[:, 0, 0]
    r0[:, 1] = (c0[1] - K[:, 1, 2]) / K[:, 1, 1]
    r0[:, 2] = 1.0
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
    Rz = _rolls(aug.roll_deg)
    K = _affine_with_roll(K, Rz, aug.scale, aug.shift, out_hw)
    pose[:, :3, :3] = pose[:, :3, :3] @ Rz
    # Perspective: rotate about an in-plane axis, then move the principal point so that the ray
    # through the image centre before the rotation still lands on the image centre.
    Rp = rodrigues(aug.persp_axis, np.radians(aug.persp_deg))
    K = _tilted_intrinsics(K, Rp, out_hw)
    pose[:, :3, :3] = pose[:, :3, :3] @ Rp
    return K, pose
