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
    """

    affine: np.ndarray
    roll_deg: np.ndarray
    scale: np.ndarray
    shift: np.ndarray
    perspective: np.ndarray
    persp_axis: np.ndarray
    persp_deg: np.ndarray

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


def sample(view_keys: np.ndarray, params: ClipParams, K_views: np.ndarray) -> Aug2D:
    """Draw the 2D augmentation of views with keys ``[V]`` and intrinsics ``K_views [V, 3, 3]``."""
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
    # torchvision's RandomPerspective moves corners by up to distortion * half-size. Tilting a
    # camera by phi shrinks the far edge by about tan(phi) * (half-size / f), so
    # tan(phi) = distortion * u * f / half-size moves the corners by that amount.
    f = 0.5 * (K_views[:, 0, 0] + K_views[:, 1, 1])
    half = 0.5 * min(Hout, Wout)
    phi = np.degrees(np.arctan(np.clip(params.perspective_distortion * pu[:, 1] * f / half, 0.0, 0.5)))
    return Aug2D(
        affine=affine,
        roll_deg=np.where(affine, roll, 0.0),
        scale=np.where(affine, scale, 1.0),
        shift=np.where(affine[:, None], shift, 0.0),
        perspective=perspective,
        persp_axis=axis,
        persp_deg=np.where(perspective, phi, 0.0),
    )


def apply(K: np.ndarray, pose: np.ndarray, aug: Aug2D, out_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """New ``(K [V, 3, 3], pose [V, 4, 4])`` realising ``aug`` on views ``(K, pose)`` (camera-to-world)."""
    Hout, Wout = out_hw
    K = np.asarray(K, np.float64).copy()
    pose = np.asarray(pose, np.float64).copy()
    c0 = np.array([(Wout - 1) / 2, (Hout - 1) / 2])
    # Roll about the optical axis: new camera axes = old axes rotated by Rz(alpha).
    a = np.radians(aug.roll_deg)
    Rz = rodrigues(np.broadcast_to([0.0, 0.0, 1.0], (len(a), 3)), a)
    R2t = np.swapaxes(Rz[:, :2, :2], -1, -2)
    c = K[:, :2, 2]
    s = aug.scale[:, None]
    c_new = s * np.einsum("vij,vj->vi", R2t, c - c0) + c0 + aug.shift
    K[:, 0, 0] *= aug.scale
    K[:, 1, 1] *= aug.scale
    K[:, :2, 2] = c_new
    pose[:, :3, :3] = pose[:, :3, :3] @ Rz
    # Perspective: rotate about an in-plane axis, then move the principal point so that the ray
    # through the image centre before the rotation still lands on the image centre.
    Rp = rodrigues(aug.persp_axis, np.radians(aug.persp_deg))
    r0 = np.stack([(c0[0] - K[:, 0, 2]) / K[:, 0, 0], (c0[1] - K[:, 1, 2]) / K[:, 1, 1], np.ones(len(K))], -1)
    r0_new = np.einsum("vji,vj->vi", Rp, r0)  # Rp^T r0: the old ray in the new camera frame
    x_new = K[:, 0, 0] * r0_new[:, 0] / r0_new[:, 2] + K[:, 0, 2]
    y_new = K[:, 1, 1] * r0_new[:, 1] / r0_new[:, 2] + K[:, 1, 2]
    K[:, 0, 2] += c0[0] - x_new
    K[:, 1, 2] += c0[1] - y_new
    pose[:, :3, :3] = pose[:, :3, :3] @ Rp
    return K, pose
