"""A Scene: frames prepared once for many clips, resident on one Warp device.

Preparing a scene unprojects and estimates normals on the device, compacts the valid points of
all frames into one cloud (the union cloud of Clips-to-Clips), builds summed-area tables for box
scoring and keeps host copies of what the host-side planning reads. Clips then only launch
kernels on data that is already there.
"""

from __future__ import annotations

import collections
import threading
from typing import Any, Sequence

import numpy as np
import warp as wp

from . import kernels
from .errors import InputError, real_number
from .keyframes import select_keyframes
from .patches import valid_sat
from .types import Frame, check_frames


class Scene:
    """Frames of one size on one device, with derived data.

    Attributes:
        frames: the input frames.
        num_frames, height, width: sizes.
        device: the Warp device holding the arrays.
        origin: ``[3]`` float64, the world point the scene's own frame is centred on (see below).
        frame_origin: ``[N, 3]`` float64, each frame's origin: ``origin`` on every row, or with
            ``own_origins`` each frame's own.
        rgb, depth, K, pose: stacked host arrays ``[N, ...]`` (float32 / uint8); ``pose`` in the
            scene's frame.
        pts3d, normals: ``[N, H, W, 3]`` host copies of the points (scene frame) and normals.
        point_range: ``[N, 2]`` int32 range of each frame's valid points in the union cloud.
        coarse_range: ``[N, 2]`` the prefix of each frame's range holding its even-row, even-column
            pixels (a half-resolution cloud).
        row_start: ``[N, 2, H + 1]`` int64: ``row_start[i, s, r]`` is the first point of frame i's
            segment s (0: the half-resolution prefix, 1: the rest) whose pixel row is >= r.
        empty: ``[N]`` bool, frames without a valid depth pixel.
        first_unposed: index of the first frame given without a ``camera_pose`` (its pose is the
            identity), or ``None``.
        depth_range: ``[N, 2]`` float64 smallest and largest valid depth of each frame.
        frustum: ``[N, 8, 3]`` float64 corners (scene frame) of each frame's frustum between those depths.
        d_*: device arrays (``d_rgb`` vec3ub ``[N, H, W]``, ``d_depth``, ``d_K``, ``d_pose``,
            ``d_pts3d`` vec3 ``[N, H, W]``, ``d_points``, ``d_colors``, ``d_normals``, ``d_point_frame``,
            ``d_point_pixel``: the union cloud of valid points, their frame and flat pixel index).

    Convention:
        Poses, points and frusta are held in the scene's frame: the world translated by
        ``-origin``, where ``origin`` is the mean camera centre rounded to a multiple of
        :data:`ORIGIN_GRID` metres (0 for scenes near the world origin). Float32 kernels lose their
        precision in world coordinates far from the origin (a ray-plane hit subtracts two numbers of
        the size of the offset): at 1e5 m, 15 % of the rendered pixels disagreed with their source and
        were masked. The grid keeps the round trip exact: a float32 world translation minus a
        multiple of 64 m is again a float32 (whenever it is no larger than the translation, as for
        every camera on the same side of the world origin as the mean centre), so :meth:`to_world`
        gives back the frames' poses bit for bit.

        With ``own_origins`` (Image-to-Clips batches of unrelated frames, which never meet) each
        frame has the origin it would have alone: a clip does not depend on which frames share
        its batch, however far apart they are. Such a scene has no common frame (``origin`` is
        None): nothing that relates its frames (overlap matrix, keyframes, union cloud) applies.
    """

    def __init__(self, frames: Sequence[Frame], device: Any = None, *, own_origins: bool = False):
        frames = list(frames)
        H, W = check_frames(frames)
        self.frames = frames
        self.num_frames = len(frames)
        self.height, self.width = H, W
        self.device = kernels.resolve_device(device)
        dev = self.device
        self.rgb = np.stack([f.rgb for f in frames])
        self.depth = np.stack([f.depth for f in frames])
        self.K = np.stack([f.K for f in frames]).astype(np.float32)
        world = np.stack([f.pose for f in frames]).astype(np.float64)
        centres = world[:, :3, 3] if own_origins else world[:, :3, 3].mean(axis=0, keepdims=True)
        origins = np.round(centres / ORIGIN_GRID) * ORIGIN_GRID if len(frames) else np.zeros((1, 3))
        self.frame_origin = np.broadcast_to(origins, (len(frames), 3)).copy()
        self.origin = origins[0].copy() if (origins == origins[0]).all() else None
        world[:, :3, 3] -= self.frame_origin
        self.pose = world.astype(np.float32)
        self.valid = self.depth > 0
        self.empty = ~self.valid.any(axis=(1, 2))
        self.first_unposed = next((i for i, f in enumerate(frames) if f.camera_pose is None), None)
        self.sats = np.stack([valid_sat(v) for v in self.valid])

        self.d_rgb = wp.array(self.rgb, dtype=wp.vec3ub, device=dev)
        self.d_depth = wp.array(self.depth, dtype=wp.float32, device=dev)
        self.d_K = wp.array(self.K, dtype=wp.mat33, device=dev)
        self.d_pose = wp.array(self.pose, dtype=wp.mat44, device=dev)
        d_valid = wp.array(self.valid, dtype=wp.bool, device=dev)
        d_pts = kernels.unproject(self.d_depth, self.d_K, self.d_pose, device=dev)
        centres = wp.array(np.ascontiguousarray(self.pose[:, :3, 3]), dtype=wp.vec3, device=dev)
        d_nrm = kernels.normals(d_pts, d_valid, centres, device=dev)
        self.d_pts3d = d_pts
        self.d_planes = kernels.surface_planes(d_pts, self.d_depth, self.d_pose, device=dev)
        self.pts3d = d_pts.numpy().reshape(self.num_frames, H, W, 3)
        self.normals = d_nrm.numpy().reshape(self.num_frames, H, W, 3)

        # Union cloud, frame by frame; inside a frame the points of the every-2nd-pixel grid come
        # first, so a prefix of each frame's range is a half-resolution cloud that views which
        # see the source downscaled splat instead (the surface pass fills between the seeds).
        yy, xx = np.mgrid[0:H, 0:W]
        coarse = ((yy % 2 == 0) & (xx % 2 == 0)).reshape(-1)
        order = np.concatenate([np.flatnonzero(coarse), np.flatnonzero(~coarse)])
        flat_parts, coarse_counts = [], []
        for i in range(self.num_frames):
            v = self.valid[i].reshape(-1)[order]
            sel = order[v]
            flat_parts.append(sel + i * H * W)
            coarse_counts.append(int(coarse[sel].sum()))
        flat = np.concatenate(flat_parts) if flat_parts else np.zeros(0, np.int64)
        counts = np.array([len(p) for p in flat_parts])
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.point_range = np.stack([starts, starts + counts], axis=1).astype(np.int32)
        self.coarse_range = np.stack([starts, starts + np.array(coarse_counts)], axis=1).astype(np.int32)
        self.num_points = int(len(flat))
        # Inside each segment (half-resolution prefix, then the rest) a frame's points are in
        # row-major order: the points of a band of rows are one contiguous range of each segment.
        rows = (flat % (H * W)) // W
        grid = np.arange(H + 1)
        self.row_start = np.zeros((self.num_frames, 2, H + 1), np.int64)
        for i in range(self.num_frames):
            s0, c, e = int(starts[i]), int(coarse_counts[i]), int(starts[i] + counts[i])
            self.row_start[i, 0] = s0 + np.searchsorted(rows[s0:s0 + c], grid, "left")
            self.row_start[i, 1] = s0 + c + np.searchsorted(rows[s0 + c:e], grid, "left")
        valid_depth = [f.depth[f.depth > 0] for f in frames]
        self.depth_range = np.array([(d.min(), d.max()) if d.size else (0.0, 0.0) for d in valid_depth], np.float64)
        # Each frame's frustum between those depths: its pixel grid's corners, in the world.
        Ks, Ts = self.K.astype(np.float64), self.pose.astype(np.float64)
        cu = np.array([-0.5, W - 0.5, -0.5, W - 0.5])
        cv = np.array([-0.5, -0.5, H - 0.5, H - 0.5])
        rays = np.stack([(cu[None] - Ks[:, 0, 2:3]) / Ks[:, 0, 0:1], (cv[None] - Ks[:, 1, 2:3]) / Ks[:, 1, 1:2],
                         np.ones((self.num_frames, 4))], -1)  # [N, 4, 3]
        d = self.depth_range
        cam = np.concatenate([rays * d[:, 0, None, None], rays * d[:, 1, None, None]], axis=1)  # [N, 8, 3]
        self.frustum = cam @ np.swapaxes(Ts[:, :3, :3], 1, 2) + Ts[:, None, :3, 3]
        point_frame = (flat // (H * W)).astype(np.int32)
        self.d_points = wp.array(self.pts3d.reshape(-1, 3)[flat], dtype=wp.vec3, device=dev)
        self.d_normals = wp.array(self.normals.reshape(-1, 3)[flat], dtype=wp.vec3, device=dev)
        self.d_colors = wp.array(self.rgb.reshape(-1, 3)[flat], dtype=wp.vec3ub, device=dev)
        self.d_point_frame = wp.array(point_frame, dtype=wp.int32, device=dev)
        self.d_point_pixel = wp.array((flat % (H * W)).astype(np.int32), dtype=wp.int32, device=dev)
        # Bounded: a service's clients choose the thresholds, and each distinct one would
        # otherwise keep an N x N matrix for the life of the scene.
        self._overlap_cache: collections.OrderedDict[tuple, np.ndarray] = collections.OrderedDict()
        self._keyframe_cache: collections.OrderedDict[tuple, list[int]] = collections.OrderedDict()
        self._cache_lock = threading.Lock()  # (a scene may be shared by threads)

    def _origin_of(self, frame: Any) -> np.ndarray:
        if frame is not None:
            return self.frame_origin[np.asarray(frame, np.int64)]
        if self.origin is None:
            raise ValueError("this scene's frames have their own origins: name the frame of each pose or point")
        return self.origin

    def to_world(self, pose: np.ndarray, frame: Any = None) -> np.ndarray:
        """Camera-to-world poses ``[..., 4, 4]`` of the scene's frame in the world (float32);
        ``frame`` (``[...]`` indices) names the frame each pose belongs to (needed with own origins)."""
        out = np.array(pose, dtype=np.float64)
        out[..., :3, 3] += self._origin_of(frame)
        return out.astype(np.float32)

    def point_to_world(self, points: np.ndarray, frame: Any = None) -> np.ndarray:
        """Points ``[..., 3]`` of the scene's frame in the world (float64); ``frame`` as in :meth:`to_world`."""
        return np.asarray(points, dtype=np.float64) + self._origin_of(frame)

    @property
    def nbytes(self) -> int:
        """Bytes held on the device (for byte-bounded caches)."""
        n = self.num_frames * self.height * self.width
        return n * (3 + 4 + 12 + 32) + self.num_points * (12 + 12 + 3 + 4 + 4) + self.num_frames * (36 + 64)

    def overlap_matrix(self, depth_threshold: float | None, stride: int = 1) -> np.ndarray:
        """Overlap matrix of the scene's frames (cached per threshold and stride; read-only, since
        later clips of the scene read the cached array)."""
        if self.origin is None:
            raise ValueError("the frames of a scene with own origins are unrelated: no overlap matrix")
        if depth_threshold is not None:
            depth_threshold = real_number(depth_threshold, "depth_threshold")
            if not (np.isfinite(depth_threshold) and depth_threshold > 0):
                raise InputError(f"depth_threshold must be positive and finite, got {depth_threshold}", "depth_threshold")
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise InputError(f"stride must be a positive integer, got {stride!r}", "stride")
        key = (None if depth_threshold is None else float(depth_threshold), int(stride))
        O = _cached(self._overlap_cache, key, self._cache_lock)
        if O is None:
            O = kernels.overlap_matrix(
                self.d_depth, self.d_K, self.d_pose, depth_threshold, stride=stride, device=self.device
            )
            O = np.array(O.numpy() if isinstance(O, wp.array) else O, dtype=np.float32)
            O.flags.writeable = False
            _store(self._overlap_cache, key, O, self._cache_lock)
        return O

    def keyframes(self, depth_threshold: float | None, stride: int, eta: float, tau: float, rho: float) -> list[int]:
        """:func:`~puzzles_warp.keyframes.select_keyframes` of :meth:`overlap_matrix`, cached: a
        service asks for the same ones on every batch, and ordering many keyframes is cubic."""
        key = (None if depth_threshold is None else float(depth_threshold), int(stride), float(eta), float(tau), float(rho))
        keys = _cached(self._keyframe_cache, key, self._cache_lock)
        if keys is None:
            keys = select_keyframes(self.overlap_matrix(depth_threshold, stride), eta, tau, rho, empty=self.empty)
            _store(self._keyframe_cache, key, keys, self._cache_lock)
        return list(keys)


ORIGIN_GRID = 64.0
"""Metres between the possible origins of a scene's frame (:class:`Scene`): a multiple of the
float32 spacing of every accepted translation (at most 0.0625 below 1e6), so that moving a float32
translation by the origin is exact."""

CACHE_ENTRIES = 8
"""Overlap matrices (and keyframe choices) a scene keeps, least recently used first out."""


def _cached(cache: collections.OrderedDict, key: tuple, lock: threading.Lock) -> Any:
    with lock:
        value = cache.get(key)
        if value is not None:
            cache.move_to_end(key)
        return value


def _store(cache: collections.OrderedDict, key: tuple, value: Any, lock: threading.Lock) -> None:
    with lock:
        cache[key] = value
        cache.move_to_end(key)
        while len(cache) > CACHE_ENTRIES:
            cache.popitem(last=False)
