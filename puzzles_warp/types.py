"""Frames in, views and clips out.

Convention:
    Pinhole camera with OpenCV axes (x right, y down, z forward); pixel ``(u, v)`` has its centre at
    ``(u, v)``; ``K`` 3x3 float32 zero-skew intrinsics in pixels; ``camera_pose`` 4x4 float32
    **camera-to-world** (world = the frame of the input poses, identity for a single frame without
    a pose); ``depth`` float32 z-depth (metres, or the input's units), ``0`` = invalid; ``rgb`` uint8
    RGB. ``pts3d = unproject(depth, K, camera_pose)`` in the world frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .camera import MAX_TRANSLATION, unproject_depth, validate_intrinsics, validate_pose
from .errors import InputError

MAX_SIDE = 16384
"""Largest accepted image side; anything larger is almost certainly a corrupt header."""

MAX_DEPTH = MAX_TRANSLATION
"""Depth above this (in the input's units) is treated as invalid, like NaN and inf: no sensor
measures 1,000 km, and a "no return" sentinel of float32 max would overflow the world points."""


@dataclass(frozen=True, eq=False)
class Frame:
    """One RGB-D frame with its camera, validated on construction.

    Args:
        rgb: ``[H, W, 3]`` uint8, RGB order.
        depth: ``[H, W]`` float z-depth (float16/32/64 accepted, stored float32). NaN, inf, negative
            values and values above :data:`MAX_DEPTH` are **treated as invalid** (stored as 0), as
            sensors emit all of them for "no measurement"; integer depth is rejected (divide raw
            sensor units by their scale).
        K: ``[3, 3]`` intrinsics: finite, ``fx, fy`` in ``[1e-3, 1e7]`` pixels, ``|cx|, |cy| <= 1e7``,
            zero skew, last row ``0 0 1`` (:func:`~puzzles_warp.camera.validate_intrinsics`).
        camera_pose: ``[4, 4]`` camera-to-world, or ``None`` for the identity. Must be finite, rigid
            (rotation orthonormal within 1e-3, det +1; it is then projected exactly onto SO(3)), with
            a translation within ``1e6`` depth units of the origin.

    The frame holds read-only copies of its arrays (depth as float32, K and the pose as float32).

    Raises:
        InputError: with a message and the offending field for any violation.
    """

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    camera_pose: np.ndarray | None = None

    def __post_init__(self) -> None:
        rgb = self.rgb
        if not isinstance(rgb, np.ndarray):
            raise InputError(f"rgb must be a numpy array, got {type(rgb).__name__}", "rgb")
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise InputError(f"rgb must have shape (H, W, 3), got {rgb.shape}", "rgb")
        if rgb.dtype != np.uint8:
            raise InputError(f"rgb must be uint8, got {rgb.dtype}", "rgb")
        H, W = rgb.shape[:2]
        if H < 1 or W < 1 or H > MAX_SIDE or W > MAX_SIDE:
            raise InputError(f"image size {H}x{W} outside 1..{MAX_SIDE}", "rgb")
        depth = self.depth
        if not isinstance(depth, np.ndarray):
            raise InputError(f"depth must be a numpy array, got {type(depth).__name__}", "depth")
        if depth.shape != (H, W):
            raise InputError(f"depth shape {depth.shape} does not match rgb {H}x{W}", "depth")
        if not np.issubdtype(depth.dtype, np.floating):
            raise InputError(
                f"depth must be floating point (metres), got {depth.dtype}; divide raw sensor values by their scale",
                "depth",
            )
        with np.errstate(over="ignore"):  # (float64 beyond float32's range becomes inf: invalid)
            depth = depth.astype(np.float32, copy=True)
        depth[~((depth > 0) & (depth <= MAX_DEPTH))] = 0.0  # (NaN fails both tests; inf the second)
        K = validate_intrinsics(self.K, "K")
        pose = None if self.camera_pose is None else validate_pose(self.camera_pose, "camera_pose")
        # Copies of the caller's arrays, read-only: a loader that decodes into one reused buffer
        # must not change frames already made, and a frame's content (its scene id) is fixed.
        rgb = np.array(rgb, order="C", copy=True)
        for a in (rgb, depth, K, pose):
            if a is not None:
                a.flags.writeable = False
        object.__setattr__(self, "rgb", rgb)
        object.__setattr__(self, "depth", depth)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "camera_pose", pose)

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])

    @property
    def valid(self) -> np.ndarray:
        """``[H, W]`` bool, depth > 0."""
        return self.depth > 0

    @property
    def pose(self) -> np.ndarray:
        """Camera-to-world pose, identity when none was given."""
        return np.eye(4, dtype=np.float32) if self.camera_pose is None else self.camera_pose

    @property
    def pts3d(self) -> np.ndarray:
        """``[H, W, 3]`` float32 world points (0 where depth is invalid)."""
        return unproject_depth(self.depth, self.K, self.pose).astype(np.float32)



def check_frames(frames: list) -> tuple[int, int]:
    """Check that ``frames`` is a non-empty list of :class:`Frame` of one size; return ``(H, W)``.

    Raises:
        InputError: naming the first offending frame.
    """
    if not frames:
        raise InputError("at least one frame is required", "frames")
    for i, f in enumerate(frames):
        if not isinstance(f, Frame):
            raise InputError(f"frames[{i}] must be a Frame, got {type(f).__name__}", f"frames[{i}]")
    H, W = frames[0].height, frames[0].width
    for i, f in enumerate(frames):
        if (f.height, f.width) != (H, W):
            raise InputError(
                f"frames[{i}] is {f.height}x{f.width}, frames[0] is {H}x{W}: frames of a scene share one size",
                f"frames[{i}]",
            )
    return H, W

@dataclass(eq=False)
class View:
    """One output view of a clip.

    Attributes:
        rgb: ``[H, W, 3]`` uint8.
        depth: ``[H, W]`` float32, finite, 0 = invalid.
        valid: ``[H, W]`` bool, exactly ``depth > 0``.
        K: ``[3, 3]`` float32 intrinsics of this view.
        camera_pose: ``[4, 4]`` float32 camera-to-world pose of this view.
        meta: per-view metadata (source frame, box, calibration mode, rotation, coverage scores,
            hole fraction, measured agreement with the source).
    """

    rgb: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    K: np.ndarray
    camera_pose: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)
    _pts3d: np.ndarray | None = field(default=None, repr=False)

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @property
    def pts3d(self) -> np.ndarray:
        """``[H, W, 3]`` float32 world points, derived from depth, K and pose (0 where invalid)."""
        if self._pts3d is None:
            self._pts3d = unproject_depth(self.depth, self.K, self.camera_pose).astype(np.float32)
        return self._pts3d


@dataclass(eq=False)
class Clip:
    """An ordered list of views with clip-level metadata (seed, parameters, keyframes, version)."""

    views: list[View]
    meta: dict[str, Any] = field(default_factory=dict)
    _blocks: dict[str, np.ndarray] | None = field(default=None, repr=False)
    _block_views: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = field(default=None, repr=False)
    """The (rgb, depth, valid) arrays each view had when ``_blocks`` was made of them."""

    def __len__(self) -> int:
        return len(self.views)

    def __getstate__(self) -> dict:
        # A copy or an unpickled clip has its own view arrays, no longer slices of the batch's.
        return {**self.__dict__, "_blocks": None, "_block_views": None}

    def stacked(self) -> dict[str, np.ndarray]:
        """Arrays stacked over views: rgb ``[M,H,W,3]``, depth ``[M,H,W]``, valid, K, camera_pose.

        Views made by the pipeline are consecutive slices of one batch array; while they still
        are (no view's array was replaced), their stacks are returned without a copy.
        """
        b, made = self._blocks, self._block_views
        # Identity, not data pointers: comparing __array_interface__ cost 0.18 ms a clip of 8 views.
        if b is not None and made is not None and len(made) == len(self.views) and all(
            v.rgb is m[0] and v.depth is m[1] and v.valid is m[2] for v, m in zip(self.views, made)
        ):
            return {**b, "K": np.stack([v.K for v in self.views]), "camera_pose": np.stack([v.camera_pose for v in self.views])}
        return {
            "rgb": np.stack([v.rgb for v in self.views]),
            "depth": np.stack([v.depth for v in self.views]),
            "valid": np.stack([v.valid for v in self.views]),
            "K": np.stack([v.K for v in self.views]),
            "camera_pose": np.stack([v.camera_pose for v in self.views]),
        }

    def to_dust3r_views(self, dataset: str = "puzzles", label: str | None = None, instance: str | None = None) -> list[dict]:
        """DUSt3R-style view dicts, the format the 3R trainers' loaders consume.

        Each dict: ``img`` float32 ``(3, H, W)`` in ``[-1, 1]``, ``depthmap`` ``(H, W)``,
        ``camera_intrinsics`` ``(3, 3)``, ``camera_pose`` ``(4, 4)`` camera-to-world, ``pts3d``
        ``(H, W, 3)`` world, ``valid_mask`` ``(H, W)`` bool, ``true_shape`` int32 ``(H, W)``, and the
        strings ``dataset``, ``label``, ``instance``. Floats are float32 only: those loaders reject
        float64.
        """
        label = label if label is not None else str(self.meta.get("scene_id", "clip"))
        out = []
        for i, v in enumerate(self.views):
            img = (v.rgb.astype(np.float32) / np.float32(127.5) - np.float32(1.0)).transpose(2, 0, 1)
            out.append(
                {
                    "img": np.ascontiguousarray(img, dtype=np.float32),
                    "depthmap": v.depth.astype(np.float32, copy=False),
                    "camera_intrinsics": v.K.astype(np.float32, copy=False),
                    "camera_pose": v.camera_pose.astype(np.float32, copy=False),
                    "pts3d": v.pts3d.astype(np.float32, copy=False),
                    "valid_mask": v.valid.astype(bool, copy=False),
                    "true_shape": np.array([v.height, v.width], dtype=np.int32),
                    "dataset": dataset,
                    "label": label,
                    "instance": instance if instance is not None else f"{self.meta.get('seed', 0)}_{i}",
                }
            )
        return out
