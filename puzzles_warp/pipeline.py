"""The Augmentor: Image-to-Clips and Clips-to-Clips on a Warp device.

Every clip is planned on the host with vectorised NumPy over all views of all clips of a call
(boxes, calibration, rotation candidates, 2D augmentation), then rendered with a fixed number of
batched kernel launches for the whole call: every rotation candidate is scored at once (on the host
for a batch's few thousand pairs, else by one coverage launch), one resample launch makes every
view that shares its source's camera centre (exact), one splat launch (plus surface resolution and
agreement) renders every view from another centre.

Convention:
    OpenCV pinhole; pixel ``(u, v)`` centred at ``(u, v)``; poses camera-to-world; depth z, 0 =
    invalid. Every returned view is consistent with its source (DESIGN.md section 1) and its
    metadata carries the measured agreement.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np
import warp as wp

from . import augment2d, calibration, kernels, motion, rng
from ._version import __version__
from .batch import ClipBatch
from .camera import crop_intrinsics, homography, invert_pose, masked_quantile, pixel_rays
from .errors import InputError
from .kernels._common import to_warp
from .keyframes import select_keyframes, split_views, subsample_keys
from .params import ClipParams
from .patches import sample_boxes
from .scene import Scene
from .staging import PinnedPool
from .types import Clip, Frame, View

EXACT_TOL = 1e-4
"""Relative depth agreement required of crops and homographies (DESIGN.md section 1)."""

MAX_TAPS = 4
MAX_AUTO_RADIUS = 4
CULL_SPLAT = True
"""On the CPU, splat each rendered view's frames only over the rows that can reach it
(:meth:`_Plan._row_bands`); switching it off changes no output (a test pins that), only the work."""
HOST_COVERAGE_PAIRS = 12_000
"""Rotation candidates are scored on the host (:func:`~puzzles_warp.kernels.coverage_pairs`, the
coverage kernel's scores exactly) while candidates x their longest sample set stays within this,
beyond it by the coverage kernel on the scene's device (the host path's time and memory, ~90 bytes
a pair, grow with the pairs). Either way the clips are the same. Measured planning on an H100 host,
ms a batch of 1 / 2 / 5 clips (about 4.6k / 9.2k / 22k pairs): host 3.41 / 5.55 / 10.16 against
kernel 4.34 / 5.98 / 9.70; on the dev box's CPU device the two break even near 30k pairs."""
HOST_COVERAGE: bool | None = None
"""Score the rotation candidates on the host (True), by the kernel (False), or as above (None)."""
UPLOAD_FIRST: bool | None = None
"""Upload every host input of a render pass before its first launch (:meth:`_Plan._render`);
``None``: on CUDA devices only. The clips are the same either way (a test pins that)."""


@dataclass
class _Spec:
    """One clip to make: its seed, its groups of views (frame, count), and the cloud it renders."""

    seed: int
    groups: list[tuple[int, int]]
    union: bool
    meta: dict = field(default_factory=dict)
    own_frame: bool = False
    """An Image-to-Clips clip of a call's frame list: its views report ``source_frame`` 0 (its one
    frame), not the frame's place among the call's distinct frames, so that a clip's metadata does
    not depend on what else shared its batch."""


# Clips-to-Clips' depth test (eq. 9's tau): the default of Augmentor.overlap_matrix too, so that
# the matrix it hands out is the one the clips' keyframes come from.
_OVERLAP_TAU = ClipParams.model_fields["overlap_depth_threshold"].default


class Augmentor:
    """Makes clips from RGB-D frames on one Warp device.

    Args:
        device: ``None`` (first CUDA device if any, else CPU), ``"cpu"``, ``"cuda:N"``.
        pinned: on a CUDA device, copy outputs to the host through reused page-locked memory
            (faster; the host arrays of returned clips then live in page-locked memory until
            they are freed). Ignored on the CPU, where outputs are never copied.
        pinned_idle_bytes: most page-locked bytes kept for reuse while no clip uses them.
    """

    def __init__(self, device: Any = None, pinned: bool = True, pinned_idle_bytes: int = 1 << 30):
        self.device = kernels.resolve_device(device)
        self.pool = PinnedPool(pinned_idle_bytes) if pinned and self.device.is_cuda else None
        # The render passes' temporaries, the same arrays batch after batch (kernels._scratch):
        # no allocation for them, and launches that replay with the arguments they had.
        self.scratch = kernels.Scratch(self.device)

    # --- public API ---------------------------------------------------------------------------
    def scene(self, frames: Sequence[Frame] | Frame) -> Scene:
        """Prepare frames once on the device for many clips (see :class:`Scene`)."""
        if isinstance(frames, Frame):
            frames = [frames]
        return Scene(frames, self.device)

    def image_to_clip(self, frame: Frame | Scene, params: ClipParams | dict | None = None, seed: int = 0) -> Clip:
        """One clip of ``params.num_views`` views from one RGB-D frame (paper 3.1)."""
        return self.image_to_clips([frame], params, [seed])[0]

    def image_to_clips(
        self, frames: Sequence[Frame | Scene] | Frame | Scene, params: ClipParams | dict | None = None, seeds: Sequence[int] = (0,)
    ) -> list[Clip]:
        """Many Image-to-Clips clips in one set of launches.

        Args:
            frames: one frame per clip (``len(frames) == len(seeds)``; frames may repeat, and
                must share one size), or a frame, a single-frame ``Scene`` or a one-element list
                used for every seed.
            params: shared clip parameters.
            seeds: one seed per clip.
        """
        params = ClipParams.parse(params)
        seeds = _check_seeds(seeds)
        if isinstance(frames, (Scene, Frame)):
            frames = [frames]
        frames = list(frames)
        if len(frames) == 1 and len(seeds) != 1:
            frames = frames * len(seeds)
        if len(frames) != len(seeds):
            raise InputError(f"got {len(frames)} frames for {len(seeds)} seeds", "seeds")
        if not seeds:
            return []
        return self._image_batch(frames, params, seeds).clips()

    def clips_to_clips(self, frames: Sequence[Frame] | Scene, params: ClipParams | dict | None = None, seed: int = 0) -> Clip:
        """One clip from N posed frames (paper 3.2): overlap matrix, keyframes, Image-to-Clips on
        the keyframes, rotated and fixed-intrinsics views rendered from the union point cloud."""
        return self.clips_to_clips_many(frames, params, [seed])[0]

    def clips_to_clips_many(self, frames: Sequence[Frame] | Scene, params: ClipParams | dict | None, seeds: Sequence[int]) -> list[Clip]:
        """Several Clips-to-Clips clips of one scene (different seeds) in one set of launches."""
        params = ClipParams.parse(params)
        seeds = _check_seeds(seeds)
        scene = frames if isinstance(frames, Scene) else self.scene(list(frames))
        return self._video_batch(scene, params, seeds).clips()

    def _image_batch(self, frames: list, params: ClipParams, seeds: list[int]) -> ClipBatch:
        if all(isinstance(f, Scene) for f in frames) and len({id(f) for f in frames}) == 1 and frames[0].num_frames == 1:
            scene = frames[0]
            index = [0] * len(seeds)
        else:
            scene, index = self._scene_of(frames)
        specs = [_Spec(seed=s, groups=[(i, params.num_views)], union=False, meta={"num_source_frames": 1},
                       own_frame=True) for s, i in zip(seeds, index)]
        return self._synthesize(scene, params, specs, "image_to_clips")

    def _video_batch(self, scene: Scene, params: ClipParams, seeds: list[int]) -> ClipBatch:
        _require_poses(scene, "Clips-to-Clips")
        stride = params.overlap_stride or max(1, int(0.01 * min(scene.height, scene.width)))
        O = scene.overlap_matrix(params.overlap_depth_threshold, stride)
        keys_all = scene.keyframes(params.overlap_depth_threshold, stride, params.eta, params.tau, params.rho)
        n_keys = min(len(keys_all), params.num_views)
        specs = []
        ckeys = rng.clip_keys(seeds)
        splits = rng.uniform(ckeys, rng.GROUP_SPLIT, n_keys) if seeds else []
        windows = rng.uniform(ckeys, rng.KEY_WINDOW) if seeds else []
        overlap = np.round(O.astype(np.float64), 6).tolist()
        for s, u, w in zip(seeds, splits, windows):
            keys = subsample_keys(keys_all, params.num_views, float(w))
            sizes = split_views(params.num_views, len(keys), u)
            specs.append(
                _Spec(
                    seed=s,
                    groups=list(zip(keys, sizes)),
                    union=scene.num_frames > 1,
                    # Each clip its own lists: a caller editing one clip's metadata edits only it.
                    meta={"keyframes": [int(k) for k in keys], "keyframes_selected": [int(k) for k in keys_all],
                          "overlap_matrix": [row[:] for row in overlap]},
                )
            )
        return self._synthesize(scene, params, specs, "clips_to_clips")

    def augment(self, frames: Sequence[Frame] | Frame | Scene, params: ClipParams | dict | None = None, seed: int = 0) -> Clip:
        """Image-to-Clips for one frame, Clips-to-Clips for several."""
        if isinstance(frames, Frame):
            frames = [frames]
        n = frames.num_frames if isinstance(frames, Scene) else len(frames)
        if n == 0:
            raise InputError("at least one frame is required", "frames")
        if n == 1:
            return self.image_to_clip(frames if isinstance(frames, Scene) else frames[0], params, seed)
        return self.clips_to_clips(frames, params, seed)

    def scene_clips(self, scene: Scene, params: ClipParams | dict | None, seeds: Sequence[int],
                    into: Callable[[int, tuple[int, int, int]], dict[str, np.ndarray] | None] | None = None) -> list[Clip]:
        """Clips of a prepared scene, one per seed, batched: Image-to-Clips for a single-frame
        scene, Clips-to-Clips otherwise (what the service calls on its hot path). ``into``: where
        each clip's images go on the host (:meth:`ClipBatch.clips`)."""
        return self.render_batch(scene, params, seeds).clips(into)

    def render_batch(self, scene: Scene, params: ClipParams | dict | None, seeds: Sequence[int]) -> ClipBatch:
        """Like :meth:`scene_clips`, with the images left on the device: a :class:`ClipBatch`
        whose ``torch()`` hands a trainer on the same GPU its views without a copy, and whose
        ``clips()`` gives the same clips as :meth:`scene_clips`."""
        if not isinstance(scene, Scene):
            raise InputError(f"render_batch takes a Scene, got {type(scene).__name__}", "scene")
        params = ClipParams.parse(params)
        seeds = _check_seeds(seeds)
        if scene.num_frames == 1:
            return self._image_batch([scene], params, seeds)
        return self._video_batch(scene, params, seeds)

    def overlap_matrix(self, frames: Sequence[Frame] | Scene, depth_threshold: float | None = _OVERLAP_TAU,
                       stride: int = 1) -> np.ndarray:
        """Overlap matrix (paper eq. 9) of posed frames: float32 ``[N, N]``, diagonal 1.

        Args:
            frames: posed frames, or a scene of them.
            depth_threshold: eq. 9's tau in depth units (the default is ``ClipParams``', which
                Clips-to-Clips uses); ``None`` counts frustum inclusion only (no depth test).
            stride: every n-th source row and column (``ClipParams.overlap_stride``'s meaning).
        """
        scene = frames if isinstance(frames, Scene) else self.scene(list(frames))
        _require_poses(scene, "the overlap matrix")
        return scene.overlap_matrix(depth_threshold, stride).copy()

    @staticmethod
    def select_keyframes(O: np.ndarray, eta: float = 0.1, tau: float = 0.2, rho: float = 0.7) -> list[int]:
        """Keyframes of an overlap matrix, ordered (see :mod:`puzzles_warp.keyframes`)."""
        return select_keyframes(O, eta, tau, rho)

    # --- internals ----------------------------------------------------------------------------
    def _scene_of(self, frames: list) -> tuple[Scene, list[int]]:
        """One scene holding the distinct frames of an Image-to-Clips call, and each clip's index."""
        distinct: list[Frame] = []
        where: dict[int, int] = {}
        index = []
        for i, f in enumerate(frames):
            if isinstance(f, Scene):
                if f.num_frames != 1:
                    raise InputError("image_to_clips takes single-frame scenes", f"frames[{i}]")
                f = f.frames[0]
            if not isinstance(f, Frame):
                raise InputError(f"frames[{i}] must be a Frame, got {type(f).__name__}", f"frames[{i}]")
            if id(f) not in where:
                where[id(f)] = len(distinct)
                distinct.append(f)
            index.append(where[id(f)])
        # Own origins: each frame's clips as they would be alone, however far apart the frames are.
        return Scene(distinct, self.device, own_origins=True), index

    def _synthesize(self, scene: Scene, params: ClipParams, specs: list[_Spec], mode: str) -> ClipBatch:
        if not specs:
            return ClipBatch.empty(self.device, params.resolution, mode)
        plan = _Plan.build(scene, params, specs)
        return ClipBatch(plan, plan.render_all(self.device, self.scratch), mode, self.pool)


def _require_poses(scene: Scene, what: str) -> None:
    """Frames related by their poses need them: unposed frames would all sit at the origin."""
    i = scene.first_unposed
    if scene.num_frames > 1 and i is not None:
        raise InputError(f"{what} of several frames needs a camera_pose in each; frames[{i}] has none",
                         f"frames[{i}].camera_pose")


def _check_seeds(seeds: Any) -> list[int]:
    if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__iter__"):
        raise InputError(f"seeds must be a sequence of integers, got {type(seeds).__name__}", "seeds")
    return [_check_seed(s, f"seeds[{i}]") for i, s in enumerate(seeds)]


def _check_seed(seed: Any, field_name: str) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise InputError(f"seed must be an integer, got {type(seed).__name__}", field_name)
    seed = int(seed)
    if not 0 <= seed <= rng.SEED_MAX:
        raise InputError(f"seed must be within [0, {rng.SEED_MAX}], got {seed}", field_name)
    return seed


class _Plan:
    """Host-side plan of every view of a call: boxes, cameras, render mode; then its rendering."""

    @classmethod
    def build(cls, scene: Scene, params: ClipParams, specs: list[_Spec]) -> "_Plan":
        self = cls()
        self.scene, self.params, self.specs = scene, params, specs
        Hout, Wout = params.resolution
        self.res = (Hout, Wout)

        # Views of all clips, flattened; keys depend only on (seed, view index in its clip).
        clip_of, m_of, frame_of, keys, group_slices = [], [], [], [], []
        offset = 0
        sizes = [sum(n for _, n in spec.groups) for spec in specs]
        # One draw for every clip: a view's key depends on its clip's seed and its index only.
        clip_view_keys = rng.view_keys(rng.clip_keys([spec.seed for spec in specs]), max(sizes))
        for c, spec in enumerate(specs):
            vk = clip_view_keys[c]
            m = 0
            for f, n in spec.groups:
                group_slices.append((offset, n, f))
                clip_of += [c] * n
                m_of += list(range(m, m + n))
                frame_of += [f] * n
                keys.append(vk[m:m + n])
                m += n
                offset += n
        V = offset
        self.V = V
        self.clip_of = np.array(clip_of, dtype=np.int64)
        # Views of a clip are consecutive: clip c has views offsets[c]:offsets[c + 1].
        self.offsets = np.searchsorted(self.clip_of, np.arange(len(specs) + 1)).astype(np.int64)
        self.m_of = np.array(m_of, dtype=np.int64)
        self.frame_of = np.array(frame_of, dtype=np.int64)
        self.keys = np.concatenate(keys).astype(np.uint64)
        self.union = np.array([specs[c].union for c in clip_of], dtype=bool)

        # 1. Ordered overlapping boxes, one schedule per group (an Image-to-Clips run each).
        self.boxes = np.zeros((V, 4))
        self.iou = np.ones(V)
        self.iou_ref = np.full(V, -1)
        self.iou_ok = np.ones(V, dtype=bool)
        self.iou_range = np.ones((V, 2))
        self.valid_fraction = np.zeros(V)
        by_size: dict[int, list[tuple[int, int]]] = {}
        for start, n, f in group_slices:
            by_size.setdefault(n, []).append((start, f))
        hw = np.array([scene.height, scene.width])
        for n, members in by_size.items():
            starts = np.array([s for s, _ in members])
            idx = starts[:, None] + np.arange(n)[None, :]
            bx = sample_boxes(
                self.keys[idx], np.tile(hw, (len(members), 1)), scene.sats, np.array([f for _, f in members]), params
            )
            self.boxes[idx] = bx.boxes
            self.iou[idx] = bx.iou
            self.iou_ref[idx] = np.where(bx.ref >= 0, self.m_of[starts][:, None] + bx.ref, -1)
            self.iou_ok[idx] = bx.iou_ok
            self.iou_range[idx] = bx.iou_range[None, :, :]
            self.valid_fraction[idx] = bx.valid_fraction

        # 2. Patch samples: a G x G grid of source pixels inside each box.
        G = params.coverage_samples
        g = (np.arange(G) + 0.5) / G
        bw = self.boxes[:, 2] - self.boxes[:, 0]
        bh = self.boxes[:, 3] - self.boxes[:, 1]
        su = self.boxes[:, 0:1, None] + g[None, None, :] * bw[:, None, None]  # [V, 1, G]
        sv = self.boxes[:, 1:2, None] + g[None, :, None] * bh[:, None, None]  # [V, G, 1]
        qx = np.clip(np.floor(su + 0.5), 0, scene.width - 1).astype(np.int64)
        qy = np.clip(np.floor(sv + 0.5), 0, scene.height - 1).astype(np.int64)
        qx, qy = np.broadcast_arrays(qx, qy)
        qx = qx.reshape(V, -1)
        qy = qy.reshape(V, -1)
        # One flat index and take(): several times faster than three-array fancy indexing.
        flat = ((self.frame_of[:, None] * scene.height + qy) * scene.width + qx).ravel()
        self.s_pts = scene.pts3d.reshape(-1, 3).take(flat, axis=0).reshape(V, -1, 3).astype(np.float64)  # [V, G*G, 3]
        self.s_nrm = scene.normals.reshape(-1, 3).take(flat, axis=0).reshape(V, -1, 3)
        self.s_depth = scene.depth.reshape(-1).take(flat).reshape(V, -1).astype(np.float64)
        self.s_valid = self.s_depth > 0
        self.s_q = np.stack([qx, qy], -1).astype(np.float64)
        n_valid = self.s_valid.sum(axis=1)

        # 3. Calibration.
        K_src = scene.K[self.frame_of].astype(np.float64)
        pose_src = scene.pose[self.frame_of].astype(np.float64)
        self.K_src, self.pose_src = K_src, pose_src
        self.K_crop = crop_intrinsics(K_src, self.boxes, self.res)
        want_fixed = rng.uniform(self.keys, rng.CALIB_MODE) < params.fixed_intrinsics_prob
        self.fixed = want_fixed & (n_valid >= calibration.MIN_POSE_POINTS)
        self.calib_note = np.where(want_fixed & ~self.fixed, "too few valid depth samples in the patch", None).astype(object)
        self.dolly = np.zeros(V)
        K_base = self.K_crop.copy()
        pose_base = pose_src.copy()
        fx_idx = np.flatnonzero(self.fixed)
        if len(fx_idx):
            # The focal is fixed per clip, by the width of the clip's first box.
            first = np.zeros(len(specs), dtype=np.int64)
            first[self.clip_of[::-1]] = np.arange(V)[::-1]
            ref_w = self.boxes[first[self.clip_of[fx_idx]], 2] - self.boxes[first[self.clip_of[fx_idx]], 0]
            kappa = calibration.focal_scale(params, ref_w)
            K_fix = calibration.fixed_intrinsics(K_src[fx_idx], kappa, self.res)
            rays = pixel_rays(K_src[fx_idx][:, None], self.s_q[fx_idx, :, 0], self.s_q[fx_idx, :, 1])
            pose_fix, dolly = calibration.fixed_pose(
                K_src[fx_idx], pose_src[fx_idx], self.boxes[fx_idx], K_fix, rays,
                self.s_depth[fx_idx], self.s_valid[fx_idx], self.res,
            )
            K_base[fx_idx] = K_fix
            pose_base[fx_idx] = pose_fix
            self.dolly[fx_idx] = dolly
        self.K_base, self.pose_base = K_base, pose_base
        self._require_sound_cameras(K_base, pose_base, "calibrated")

        # 4. Centroid rotations: all candidates of all gated views scored at once.
        gate = (self.m_of > 0) & (rng.uniform(self.keys, rng.ROT_GATE) < params.rotation_prob)
        self.rot_status = np.where(self.m_of == 0, "first_view", np.where(gate, "pending", "not_sampled")).astype(object)
        enough = n_valid >= calibration.MIN_POSE_POINTS
        self.rot_status[gate & ~enough] = "too_few_points"
        self.rotated = np.zeros(V, dtype=bool)
        self.rot_angle = np.full(V, np.nan)
        self.rot_axis = np.zeros((V, 3))
        self.centroid = np.zeros((V, 3))
        self.front_cov = np.full(V, np.nan)
        self.img_cov = np.full(V, np.nan)
        self.pose_rot = pose_base.copy()
        r_idx = np.flatnonzero(gate & enough)
        if len(r_idx):
            self._rotate(r_idx)

        # 5. 2D augmentation as camera changes, then the render mode of each view.
        # (The perspective angles are solved where the augmentation meets its intrinsics: _finalize.)
        self.aug = augment2d.sample(self.keys, params)
        self.splat = self._needs_render()
        self.K_final = np.zeros((V, 3, 3), np.float32)
        self.pose_final = np.zeros((V, 4, 4), np.float32)
        self.aug_outside = np.zeros(V)
        self.to_unaugmented = np.zeros((V, 3, 3))
        self._finalize(np.arange(V), K_base, self.pose_rot)
        self._require_sound_cameras(self.K_final, self.pose_final, "final")
        self.hole_fraction = np.full(V, np.nan)
        self.motion_holes = np.full(V, np.nan)
        return self

    @property
    def pose_out(self) -> np.ndarray:
        """The views' final poses in the world (planned and rendered in the scene's frame; a view
        rendered again in a later pass changes its final pose, so this is derived when asked)."""
        return self.scene.to_world(self.pose_final, self.frame_of)

    def _require_sound_cameras(self, K: np.ndarray, pose: np.ndarray, stage: str) -> None:
        """Raise :class:`InputError` (the request's fault, not the service's) when a derived camera
        is unusable as float32: a non-finite entry, or a focal that is not positive.

        The inputs' bounds (:data:`~puzzles_warp.camera.FOCAL_RANGE`, the box and affine scale
        bounds of :class:`ClipParams`) keep every camera of real scenes far from this; the check
        turns a combination of extremes that still gets here into a clear 422 instead of a kernel's
        failed argument check."""
        with np.errstate(over="ignore", invalid="ignore"):
            K32 = np.asarray(K).astype(np.float32)
            P32 = np.asarray(pose).astype(np.float32)
        ok = (np.isfinite(K32).all(axis=(1, 2)) & np.isfinite(P32).all(axis=(1, 2))
              & (K32[:, 0, 0] > 0) & (K32[:, 1, 1] > 0))
        if not ok.all():
            v = int(np.flatnonzero(~ok)[0])
            raise InputError(
                f"clip {int(self.clip_of[v])} view {int(self.m_of[v])}: its {stage} camera is degenerate in float32 "
                f"(fx={float(K[v, 0, 0]):.3g}, fy={float(K[v, 1, 1]):.3g}); the scene's cameras and the params "
                "(box_scale, fixed_focal_scale, affine_scale, resolution) are too extreme together", "params")

    def _needs_render(self) -> np.ndarray:
        """Views from another centre than their source's (rotated, or dollied) are rendered; the
        others are exact homographies of the source."""
        return self.rotated | (self.fixed & (np.abs(self.dolly) > 1e-6 * self.s_depth.max(axis=1, initial=0.0)))

    def _rotate(self, r_idx: np.ndarray) -> None:
        params = self.params
        C = params.rotation_candidates
        axes, angles = motion.sample_rotations(self.keys[r_idx], params)
        valid = self.s_valid[r_idx]
        cnt = valid.sum(axis=1)
        centroid = np.matmul(valid[:, None, :].astype(np.float64), self.s_pts[r_idx])[:, 0] / cnt[:, None]
        cand = motion.centroid_rotation(self.pose_base[r_idx], centroid, axes, angles)  # [R, C, 4, 4]
        pts = self.s_pts[r_idx][valid].astype(np.float32)
        nrm = self.s_nrm[r_idx][valid].astype(np.float32)
        starts = np.concatenate([[0], np.cumsum(cnt)[:-1]])
        Kc = np.repeat(self.K_base[r_idx], C, axis=0).astype(np.float32)
        Pc = cand.reshape(-1, 4, 4).astype(np.float32)
        on_host = HOST_COVERAGE
        if on_host is None:
            on_host = len(Kc) * int(cnt.max()) <= HOST_COVERAGE_PAIRS
        if on_host:
            # A batch's few thousand (candidate, sample) pairs score on the host, exactly as the
            # kernel scores them: a device round trip would be the planning's one wait for the GPU.
            # (Cameras derived from the validated base cameras: no boundary checks. A candidate that
            # came out non-finite would score 0 here, where the kernel's check would refuse it.)
            front, img = kernels.coverage_pairs(pts, nrm, Kc, Pc, np.repeat(starts, C), np.repeat(cnt, C), self.res[0],
                                                self.res[1], params.theta_valid_deg)
        else:
            ranges = np.repeat(np.stack([starts, starts + cnt], -1), C, axis=0).astype(np.int32)
            front, img = kernels.coverage(pts, nrm, Kc, Pc, self.res[0], self.res[1], params.theta_valid_deg,
                                          point_ranges=ranges, device=self.scene.device)
        front = np.asarray(front).reshape(len(r_idx), C)
        img = np.asarray(img).reshape(len(r_idx), C)
        best, passes = motion.choose_candidate(front, img, params)
        # Report the chosen candidate's scores, or the best-scoring failure's when none passes.
        report = np.where(best >= 0, best, np.argmax(np.minimum(front, img), axis=-1))
        rows = np.arange(len(r_idx))
        self.front_cov[r_idx] = front[rows, report]
        self.img_cov[r_idx] = img[rows, report]
        self.centroid[r_idx] = centroid
        ok = best >= 0
        self.rot_status[r_idx] = np.where(ok, "applied", "no_valid_candidate")
        hit = r_idx[ok]
        self.rotated[hit] = True
        self.rot_angle[hit] = np.degrees(angles[rows[ok], best[ok]])
        self.rot_axis[hit] = axes[rows[ok], best[ok]]
        self.pose_rot[hit] = cand[rows[ok], best[ok]]

    def _finalize(self, idx: np.ndarray, K: np.ndarray, pose: np.ndarray) -> None:
        """Apply the views' 2D augmentation to cameras ``(K, pose)`` of views ``idx`` (float32 out),
        and the map from each view's pixels to the un-augmented view: ``max_hole_fraction`` is tested
        on the pixels it maps inside (holes of the camera motion), not on the corners a roll or a
        shift brings in, which the source may never have seen. ``aug_outside`` is the share of the
        view outside (sampled on a grid; metadata). The perspective angles are solved for ``K``
        first: a view planned again with other intrinsics (its crop) gets its own."""
        # The views' rows once, by take (fancy indexing's rows at half its cost; none is written to).
        K_idx, pose_idx = K.take(idx, axis=0), pose.take(idx, axis=0)
        augment2d.retilt(self.aug, idx, K_idx, self.res)
        sub = augment2d.Aug2D(**{k: getattr(self.aug, k).take(idx, axis=0) for k in vars(self.aug)})
        Kf, Pf = augment2d.apply(K_idx, pose_idx, sub, self.res)
        with np.errstate(over="ignore"):  # (an overflow is refused by _require_sound_cameras)
            self.K_final[idx] = Kf.astype(np.float32)
            self.pose_final[idx] = Pf.astype(np.float32)
        Hout, Wout = self.res
        grid = _outside_grid(Hout, Wout)
        Hm = homography(K_idx, pose_idx[:, :3, :3], Kf, Pf[:, :3, :3])
        self.to_unaugmented[idx] = Hm
        h = Hm @ grid
        with np.errstate(all="ignore"):
            x, y = h[:, 0] / h[:, 2], h[:, 1] / h[:, 2]
        inside = (h[:, 2] > 0) & (x >= -0.5) & (x < Wout - 0.5) & (y >= -0.5) & (y < Hout - 0.5)
        # (The mean as np.mean makes it, an exact count over the size, without its float64 sum.)
        self.aug_outside[idx] = 1.0 - inside.sum(axis=1) / inside.shape[1]

    # --- rendering ------------------------------------------------------------------------------
    def render_all(self, device, scratch: kernels.Scratch | None = None) -> dict[str, Any]:
        """Render every view into one device array per output (``rgb``, ``depth``, ``valid``);
        per-view agreement statistics come back to the host (``stats``, ``masked``). The passes'
        temporaries come from ``scratch`` when no other batch holds it (else they are new)."""
        held = scratch.hold() if scratch is not None else None
        try:
            return self._render_passes(device, held)
        finally:
            if held is not None:
                held.release()

    def _render_passes(self, device, scratch: kernels.Scratch | None) -> dict[str, Any]:
        V = self.V
        Hout, Wout = self.res
        # The views of every pass land in their slots of one device array per output, which then
        # leaves the device in one copy each (on the CPU, .numpy() is a view: no copy at all).
        out = {
            "rgb": wp.empty((V, Hout, Wout), dtype=wp.vec3ub, device=device),
            "depth": wp.empty((V, Hout, Wout), dtype=wp.float32, device=device),
            "valid": wp.empty((V, Hout, Wout), dtype=wp.bool, device=device),
            "stats": np.zeros((V, 3), np.float64),
            "masked": np.zeros(V, np.int64),
            # Agreement statistics stay on the device until the clips are made (no host sync on
            # the render path for them); later passes override earlier ones, in order.
            "pending": [],
        }
        todo = np.arange(V)
        for _ in range(3):
            if len(todo) == 0:
                break
            self._render(todo, out, device, scratch)
            # (NaN for exact views: never over.)
            over = todo[self.splat[todo] & (self.motion_holes[todo] > self.params.max_hole_fraction)]
            if len(over) == 0:
                break
            # Too many holes: a rotated view drops its rotation; an unrotated fixed-intrinsics view
            # falls back to the exact crop (varying intrinsics).
            drop = over[self.rotated[over]]
            self.rotated[drop] = False
            self.rot_status[drop] = "too_many_holes"
            self.pose_rot[drop] = self.pose_base[drop]
            back = over[~np.isin(over, drop)]
            self.fixed[back] = False
            self.calib_note[back] = "too many holes in the rendered fixed-intrinsics view"
            self.K_base[back] = self.K_crop[back]
            self.pose_base[back] = self.pose_src[back]
            self.pose_rot[back] = self.pose_src[back]
            self.dolly[back] = 0.0
            self.splat = self._needs_render()
            self._finalize(over, self.K_base, self.pose_rot)
            self.hole_fraction[back] = np.nan
            self.motion_holes[back] = np.nan
            todo = over
        return out

    def _render(self, idx: np.ndarray, out: dict, device, scratch: kernels.Scratch | None = None) -> None:
        """Render views ``idx`` into their slots of ``out``: the rendered views (``splat``) first,
        then the exact homographies.

        On CUDA every host array of the pass goes to the device before the first launch. An upload
        from pageable memory first waits for the work already queued on the stream, so an upload
        between launches stalls the host until the device catches up (and, with several processes
        on one GPU, until the device turns to this one). The splat's ranges and radii are uploaded
        by the splat call itself, before its launch. The one intended wait is the hole count, read
        after the pass's last launch.
        """
        scene = self.scene
        Hout, Wout = self.res
        hs = idx[~self.splat[idx]]
        ss = idx[self.splat[idx]]
        K32 = self.K_final
        P32 = self.pose_final
        # (On the CPU NumPy inputs cost nothing, and the taps balance the launch threads.)
        up = device.is_cuda if UPLOAD_FIRST is None else UPLOAD_FIRST
        if len(hs):
            f = self.frame_of[hs]
            # The views' rows once, by take (fancy indexing's rows at half its cost; none is written to).
            K_src, K_hs, P_hs = scene.K.take(f, axis=0), K32.take(hs, axis=0), P32.take(hs, axis=0)
            Hm = homography(K_src, scene.pose.take(f, axis=0)[:, :3, :3], K_hs, P_hs[:, :3, :3]).astype(np.float32)
            ratio = K_src[:, 0, 0].astype(np.float64) / K_hs[:, 0, 0]
            # (np.clip and np.round without their wrappers: rint, then the maximum and the minimum.)
            taps = np.minimum(np.maximum(np.rint(ratio), 1.0), MAX_TAPS).astype(np.int32)
            # resample checks NumPy inputs only, and these may go up as Warp arrays. (The taps are
            # clipped into range; a NaN ratio, the one escape, comes with a NaN homography.)
            if not np.isfinite(Hm).all():
                raise InputError("a view's homography to its source is not finite in float32: the scene's cameras "
                                 "and the params are too extreme together", "params")
            h_items = [(K_hs, wp.mat33), (P_hs, wp.mat44), (f, wp.int32), (Hm, wp.mat33), (taps, wp.int32),
                       (np.zeros(len(hs), bool), wp.bool), (hs, wp.int32)]
            if not up:
                h_K, h_P = to_warp(K_hs, wp.mat33, device, "K"), to_warp(P_hs, wp.mat44, device, "camera_pose")
                h_f, h_H, h_taps, h_nb = to_warp(f, wp.int32, device, "frame_index"), Hm, taps, False
                h_slots = self._slots(hs, device)
        if len(ss):
            radius, coarse = self._footprint(ss)
            ranges = self._splat_ranges(ss, radius, coarse)
            K_ss, P_ss, ref_ss = K32.take(ss, axis=0), P32.take(ss, axis=0), self.to_unaugmented.take(ss, axis=0)
            s_items = [(K_ss, wp.mat33), (P_ss, wp.mat44), (np.ones(len(ss), bool), wp.bool), (ref_ss, wp.mat33d),
                       (ss, wp.int32)]
            if not up:
                s_K, s_P = to_warp(K_ss, wp.mat33, device, "K"), to_warp(P_ss, wp.mat44, device, "camera_pose")
                s_nb, s_ref, s_slots = True, ref_ss, self._slots(ss, device)
        if up:
            # Cameras, frame indices and slots of both kinds of view go to the device in one upload
            # a pass (the planning validated them), not once per kernel call.
            items = (h_items if len(hs) else []) + (s_items if len(ss) else [])
            views = kernels.upload_packed(items, device, pack=True, scratch=scratch, name="render.pass")
            if len(hs):
                h_K, h_P, h_f, h_H, h_taps, h_nb, h_slots = views[:len(h_items)]
            if len(ss):
                s_K, s_P, s_nb, s_ref, s_slots = views[len(views) - len(s_items):]
        if len(ss):
            _, splat_depth, _, index = kernels.splat(
                scene.d_points, scene.d_colors, s_K, s_P, Hout, Wout, radius=radius,
                point_ranges=ranges, return_index=True, device=device, scratch=scratch,
            )
            depth, rgb, valid, source = kernels.resolve_surface(
                index, splat_depth, scene.d_points, scene.d_normals, scene.d_point_frame, scene.d_point_pixel,
                scene.d_planes, scene.d_rgb, scene.d_K, scene.d_pose, s_K, s_P, device=device, scratch=scratch,
            )
            # Holes: pixels that no point covered and no neighbour's surface filled, in the whole view
            # and where it maps into the un-augmented view (counted now, read after the exact
            # views' launches, so that the wait overlaps their host work).
            covered = kernels.count_within(source, s_ref, device=device, scratch=scratch)  # (a device array)
            agree, _, pre = kernels.agreement(
                depth, s_K, s_P, source, scene.d_depth, scene.d_K, scene.d_pose,
                rel_tol=EXACT_TOL, neighbourhood=s_nb, device=device, scratch=scratch,
            )
            # Resolved pixels lie on source triangles, so all should agree; any that do not are
            # masked invalid, and the view reports the agreement of what it returns.
            kernels.mask_disagreeing(agree, depth, valid, device=device)
            self._place(out, s_slots, rgb, depth, valid)
            out["pending"].append((ss, pre, "surface"))
        if len(hs):
            rgb, depth, valid = kernels.resample(scene.d_rgb, scene.d_depth, h_H, h_f, Hout, Wout, taps=h_taps, device=device,
                                                 scratch=scratch)
            _, _, stats = kernels.agreement(
                depth, h_K, h_P, h_f, scene.d_depth, scene.d_K, scene.d_pose,
                rel_tol=EXACT_TOL, neighbourhood=h_nb, device=device, scratch=scratch,
            )
            self._place(out, h_slots, rgb, depth, valid)
            out["pending"].append((hs, stats, "exact"))
        if len(ss):
            c = _np(covered).astype(np.float64)
            self.hole_fraction[ss] = 1.0 - c[:, 2] / float(Hout * Wout)
            # A view that maps nowhere into its un-augmented view (no such augmentation is drawn)
            # is judged on all its pixels.
            self.motion_holes[ss] = np.where(c[:, 1] > 0, 1.0 - c[:, 0] / np.maximum(c[:, 1], 1.0), self.hole_fraction[ss])

    @staticmethod
    def _settle(out: dict) -> None:
        """Bring the passes' agreement statistics to the host: ``stats`` (valid, agreeing, worst
        relative error) and ``masked`` (pixels the surface pass masked) per view."""
        for idx, dev_stats, kind in out.pop("pending", []):
            st = _np(dev_stats)
            if kind == "exact":
                out["stats"][idx] = st[:, :3]
                out["masked"][idx] = 0
            else:
                # Masked pixels are the valid ones that disagreed; what remains all agrees.
                out["stats"][idx] = st[:, [1, 1, 3]]
                out["masked"][idx] = (st[:, 0] - st[:, 1]).astype(np.int64)

    @staticmethod
    def _slots(idx: np.ndarray, device) -> Any:
        """Views' slots in the batch arrays, for a pass that does not upload first: one upload
        for the scatter on CUDA (the CPU copies with NumPy slots directly)."""
        slots = idx.astype(np.int32)
        return wp.array(slots, dtype=wp.int32, device=device) if device.is_cuda else slots

    @staticmethod
    def _place(out: dict, slots: Any, rgb, depth, valid) -> None:
        kernels.scatter_images(rgb, depth, valid, slots, out)

    def _splat_ranges(self, ss: np.ndarray, radius: np.ndarray, coarse: np.ndarray) -> np.ndarray:
        """Point ranges ``[S, R, 2]`` that rendered views ``ss`` splat: their frame's points, or
        every frame's (union cloud, Clips-to-Clips); only the half-resolution prefix for views
        that see the source downscaled; on the CPU, of each frame only the band of rows that can
        reach the view (:meth:`_row_bands`), two ranges a frame (one per segment of the cloud)."""
        scene = self.scene
        S, N, H = len(ss), scene.num_frames, scene.height
        own = self.frame_of[ss]
        union = self.union[ss]
        if not (CULL_SPLAT and scene.device.is_cpu):
            # Whole frames, one range each. On CUDA the splat is ~5 % of the device time, and the
            # bands' host work (~0.4 ms a batch) would cost more than the points they save.
            if not union.any():
                # (Each view's own frame only: the where of the frames' ranges it picks.)
                own_range = np.where(coarse[:, None], scene.coarse_range.take(own, axis=0),
                                     scene.point_range.take(own, axis=0))  # [S, 2]
                return np.ascontiguousarray(own_range[:, None, :], dtype=np.int32)
            full = np.where(coarse[:, None, None], scene.coarse_range[None], scene.point_range[None])  # [S, N, 2]
            alone = ~union
            if not alone.any():  # (every view splats the union cloud: Clips-to-Clips)
                return np.ascontiguousarray(full, dtype=np.int32)
            rows = np.arange(S)
            ranges = full.copy()
            ranges[alone, :, 1] = ranges[alone, :, 0]  # empty ranges (start, start) ...
            ranges[rows[alone], own[alone]] = full[rows[alone], own[alone]]  # ... but their own frame
            return np.ascontiguousarray(ranges, dtype=np.int32)
        frames = np.arange(N)[None, :] if union.any() else own[:, None]  # [S or 1, F]
        frames = np.broadcast_to(frames, (S, frames.shape[1]))
        band = self._row_bands(ss, radius, frames)  # [S, F, 2]
        lo = np.clip(band[..., 0], 0, H)
        hi = np.maximum(np.clip(band[..., 1] + 1, 0, H), lo)
        seg = np.arange(2)
        seg_lo = scene.row_start[frames[..., None], seg, lo[..., None]]  # [S, F, 2]
        seg_hi = scene.row_start[frames[..., None], seg, hi[..., None]]
        # Not splatted: the other frames of an Image-to-Clips view; the full-resolution segment
        # of a view that splats the half-resolution prefix only.
        keep = union[:, None] | (frames == own[:, None])
        seg_hi[..., 0] = np.where(keep, seg_hi[..., 0], seg_lo[..., 0])
        seg_hi[..., 1] = np.where(keep & ~coarse[:, None], seg_hi[..., 1], seg_lo[..., 1])
        return np.ascontiguousarray(np.stack([seg_lo, seg_hi], -1).reshape(S, -1, 2), dtype=np.int32)

    def _row_bands(self, ss: np.ndarray, radius: np.ndarray, frames: np.ndarray) -> np.ndarray:
        """Rows ``[S, F, 2]`` (first, last; inclusive) of frames ``frames [S, F]`` whose points can
        land in each view ``ss``, or all rows where that cannot be bounded.

        The frame's points lie in its frustum between its smallest and largest valid depth (a
        convex body: 8 corners, ``Scene.frustum``), so their view depths lie between the corners'
        view depths ``zlo, zhi``. The points a view can see (inside its pixels widened by the
        splat radius, depth in ``[zlo, zhi]``) thus lie in a truncated pyramid whose 8 corners,
        when all in front of the source camera, project to a convex polygon containing their
        source pixels. Its rows, widened by two for rounding, bound the rows to splat: culling
        changes nothing a view receives, only how many points are tried.
        """
        scene = self.scene
        H = scene.height
        Hout, Wout = self.res
        P = self.pose_final[ss].astype(np.float64)
        Kv = self.K_final[ss].astype(np.float64)
        S, F = frames.shape
        full = np.tile(np.array([0, H - 1]), (S, F, 1))
        Ks = scene.K[frames].astype(np.float64)  # [S, F, 3, 3]
        Ts = scene.pose[frames].astype(np.float64)
        d = scene.depth_range[frames]  # [S, F, 2]
        # The frames' frustum corners' depths in each view: the depth range of their points there.
        zv = np.einsum("sfkc,sc->sfk", scene.frustum[frames] - P[:, None, None, :3, 3], P[:, :3, 2])  # [S, F, 8]
        zlo, zhi = zv.min(axis=2), zv.max(axis=2)
        # The view's truncated pyramid, its pixels widened by radius + 1.
        m = radius.astype(np.float64) + 1.0
        uu = np.stack([-0.5 - m, Wout - 0.5 + m, -0.5 - m, Wout - 0.5 + m], -1)  # [S, 4]
        vv = np.stack([-0.5 - m, -0.5 - m, Hout - 0.5 + m, Hout - 0.5 + m], -1)
        vr = np.stack([(uu - Kv[:, 0, 2:3]) / Kv[:, 0, 0:1], (vv - Kv[:, 1, 2:3]) / Kv[:, 1, 1:2], np.ones((S, 4))], -1)
        pyr = np.concatenate([vr[:, None] * zlo[..., None, None], vr[:, None] * zhi[..., None, None]], axis=2)  # [S, F, 8, 3]
        pw = np.einsum("sfkc,sdc->sfkd", pyr, P[:, :3, :3]) + P[:, None, None, :3, 3]
        # Into each source camera.
        ps = np.einsum("sfkc,sfcd->sfkd", pw - Ts[:, :, None, :3, 3], Ts[:, :, :3, :3])
        zs = ps[..., 2]
        ok = (zlo > 1e-6 * np.maximum(np.abs(zhi), 1e-12)) & (zhi > zlo) & (d[..., 1] > 0) & np.all(zs > 1e-9, axis=2)
        with np.errstate(all="ignore"):
            v = Ks[:, :, None, 1, 1] * ps[..., 1] / zs + Ks[:, :, None, 1, 2]
        lo = np.floor(np.nanmin(np.where(ok[..., None], v, 0.0), axis=2)) - 2
        hi = np.ceil(np.nanmax(np.where(ok[..., None], v, 0.0), axis=2)) + 2
        band = np.stack([np.clip(lo, -1, H), np.clip(hi, -1, H)], -1).astype(np.int64)
        return np.where(ok[..., None] & np.isfinite(np.stack([lo, hi], -1)), band, full)

    def _footprint(self, ss: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-view splat radius and whether the half-resolution cloud suffices.

        Each patch sample's magnification (output pixels per source pixel) is the ratio of focal
        over distance, times the foreshortening the view removes (``cos_view / cos_source`` when
        the view sees the surface more squarely than the source did). With ``m`` the views' 90th
        percentile, seeds of a cloud of stride ``s`` land ``s m`` pixels apart; the surface pass
        closes gaps of up to two pixels (from the neighbours' surfaces), so the half-resolution
        cloud is used when ``2 m <= 2`` and the radius grows only past that.
        """
        # (take, not fancy indexing: the same rows, at half its cost on a batch's few views.)
        P = self.pose_final.take(ss, axis=0).astype(np.float64)
        X = self.s_pts.take(ss, axis=0)
        Tinv = invert_pose(P)
        z_view = (np.matmul(X, np.swapaxes(Tinv[:, :3, :3], 1, 2)) + Tinv[:, None, :3, 3])[..., 2]
        ok = self.s_valid.take(ss, axis=0) & (z_view > 1e-6)
        f_view = self.K_final[:, 0, 0].take(ss).astype(np.float64)[:, None]
        f_src = self.K_src[:, 0, 0].take(ss)[:, None]
        mag = (f_view / np.where(ok, z_view, 1.0)) / (f_src / np.where(ok, self.s_depth.take(ss, axis=0), 1.0))
        # Coordinates first ([3, S, N]): a sum over xyz is then two additions of contiguous rows, in
        # np.sum's order (a reduction over an axis of three, or a broadcast along it, costs an inner
        # loop call per sample); norms as np.linalg.norm computes them.
        Xt = np.ascontiguousarray(X.transpose(2, 0, 1))
        n = np.ascontiguousarray(self.s_nrm.take(ss, axis=0).transpose(2, 0, 1), dtype=np.float64)
        nn = n * n
        has_n = (nn[0] + nn[1]) + nn[2] > 0.5

        def cos_to(centre):
            d = Xt - centre.T[:, :, None]
            nd = n * d
            dd = d * d
            return np.abs((nd[0] + nd[1]) + nd[2]) / np.maximum(np.sqrt((dd[0] + dd[1]) + dd[2]), 1e-12)

        cos_s = cos_to(self.pose_src[:, :3, 3].take(ss, axis=0))
        cos_v = cos_to(P[:, :3, 3])
        # (np.clip's own order: the maximum, then the minimum; NaN stays NaN.)
        mag = mag * np.where(has_n, np.minimum(np.maximum(cos_v / np.maximum(cos_s, 0.05), 1.0), 8.0), 1.0)
        m = masked_quantile(mag, ok, 0.9)
        m = np.where(np.isfinite(m), m, 1.0)
        coarse = 2.0 * m <= 2.0
        spacing = np.where(coarse, 2.0 * m, m)
        radius = np.minimum(np.ceil(np.maximum(spacing - 2.0, 0.0) / 2.0), MAX_AUTO_RADIUS).astype(np.int32)
        if self.params.splat_radius is not None:
            radius = np.full(len(ss), self.params.splat_radius, np.int32)
        return radius, coarse

    # --- output ---------------------------------------------------------------------------------
    def clips(self, out: dict) -> list[Clip]:
        """Host clips from ``out`` with ``rgb`` ``[V,H,W,3]``, ``depth``, ``valid`` as NumPy arrays,
        or (``out["placed"][c]``) clip ``c``'s own ``[M, ...]`` arrays of some of them."""
        self._settle(out)
        # Per clip, where its views' images are: its placed arrays, else slices of the batch's.
        offsets = self.offsets.tolist()
        placed = out.get("placed") or [None] * len(self.specs)
        blocks = []
        for c in range(len(self.specs)):
            s0, s1 = offsets[c], offsets[c + 1]
            own = placed[c] or {}
            blocks.append({n: own[n] if n in own else out[n][s0:s1] for n in ("rgb", "depth", "valid")})
        params_json = self.params.model_dump(mode="json")
        clips = [Clip(views=[], meta={}) for _ in self.specs]
        # Each view's K and pose its own rows of one copy (pose_out is made afresh), not the plan's.
        K_out = self.K_final.copy()
        pose_out = self.pose_out
        # Convert every per-view array to Python lists once: a loop of float() calls per field
        # and view costs more than the rest of the host work on large batches.
        stats = out["stats"]
        L = {
            "clip": self.clip_of.tolist(), "index": self.m_of.tolist(),
            "frame": np.where(np.array([s.own_frame for s in self.specs])[self.clip_of], 0, self.frame_of).tolist(),
            "box": self.boxes.tolist(), "iou": self.iou.tolist(), "iou_ref": self.iou_ref.tolist(),
            "iou_range": self.iou_range.tolist(), "iou_ok": self.iou_ok.tolist(), "vf": self.valid_fraction.tolist(),
            "fixed": self.fixed.tolist(), "calib_note": self.calib_note.tolist(), "dolly": self.dolly.tolist(),
            "rotated": self.rotated.tolist(), "angle": self.rot_angle.tolist(), "axis": self.rot_axis.tolist(),
            "centroid": self.scene.point_to_world(self.centroid, self.frame_of).tolist(),
            "rot_status": self.rot_status.tolist(),
            "front": np.where(np.isfinite(self.front_cov), self.front_cov, -1.0).tolist(),
            "img": np.where(np.isfinite(self.img_cov), self.img_cov, -1.0).tolist(), "splat": self.splat.tolist(),
            "holes": np.where(np.isfinite(self.hole_fraction), self.hole_fraction, -1.0).tolist(),
            "motion_holes": np.where(np.isfinite(self.motion_holes), self.motion_holes, -1.0).tolist(),
            "outside": self.aug_outside.tolist(), "n_valid": stats[:, 0].astype(np.int64).tolist(),
            "n_agree": stats[:, 1].astype(np.int64).tolist(), "worst": stats[:, 2].tolist(),
            "masked": out["masked"].tolist(),
        }
        for v in range(self.V):
            n_valid, splat, fixed = L["n_valid"][v], L["splat"][v], L["fixed"][v]
            holes, motion_holes, front, img = L["holes"][v], L["motion_holes"][v], L["front"][v], L["img"][v]
            meta = {
                "index": L["index"][v],
                "source_frame": L["frame"][v],
                "box": L["box"][v],
                "iou": L["iou"][v],
                "iou_ref": L["iou_ref"][v],
                "iou_range": L["iou_range"][v],
                "iou_in_schedule": L["iou_ok"][v],
                "box_valid_fraction": L["vf"][v],
                "calibration": "fixed" if fixed else "varying",
                "calibration_note": L["calib_note"][v],
                "dolly": L["dolly"][v] if fixed else None,
                "rotation": None
                if not L["rotated"][v]
                else {"angle_deg": L["angle"][v], "axis": L["axis"][v], "centroid": L["centroid"][v]},
                "rotation_status": str(L["rot_status"][v]),
                "front_cov": None if front < 0 else front,
                "img_cov": None if img < 0 else img,
                "render": "splat" if splat else "homography",
                "hole_fraction": holes if splat and holes >= 0 else None,
                "motion_hole_fraction": motion_holes if splat and motion_holes >= 0 else None,
                "outside_fraction_2d": L["outside"][v],
                "augment_2d": self.aug.meta(v),
                "agreement": {
                    "mode": "sampled" if splat else "exact",
                    "rel_tol": EXACT_TOL,
                    "valid_pixels": n_valid,
                    "agree_fraction": 1.0 if n_valid == 0 else L["n_agree"][v] / n_valid,
                    "max_rel_err": L["worst"][v],
                    "masked_pixels": L["masked"][v],
                },
            }
            c = L["clip"][v]
            i, b = v - offsets[c], blocks[c]
            clips[c].views.append(
                View(
                    rgb=b["rgb"][i],
                    depth=b["depth"][i],
                    valid=b["valid"][i],
                    K=K_out[v],
                    camera_pose=pose_out[v],
                    meta=meta,
                )
            )
        # Views of a clip are consecutive in the batch: their stacks are slices, no copy.
        for c in range(len(self.specs)):
            if len(clips[c].views):
                clips[c]._blocks = blocks[c]
                clips[c]._block_views = [(v.rgb, v.depth, v.valid) for v in clips[c].views]
        list_params = [k for k, v in params_json.items() if isinstance(v, list)]
        device = str(self.scene.device)
        for c, spec in enumerate(self.specs):
            # Each clip its own copy (values are scalars or lists of scalars).
            params_c = params_json.copy()
            for k in list_params:
                params_c[k] = params_c[k][:]
            clips[c].meta.update(
                {
                    "seed": spec.seed,
                    "params": params_c,
                    "version": __version__,
                    "device": device,
                    "num_source_frames": self.scene.num_frames,
                    "source_size": [self.scene.height, self.scene.width],
                    **spec.meta,
                }
            )
        return clips


@functools.lru_cache(maxsize=64)
def _outside_grid(height: int, width: int, n: int = 24) -> np.ndarray:
    """``[3, n * n]`` homogeneous pixel centres of an n x n grid over an output view, where
    ``aug_outside`` is sampled (read-only: shared by every call of one resolution)."""
    gu, gv = np.meshgrid((np.arange(n) + 0.5) / n * width - 0.5, (np.arange(n) + 0.5) / n * height - 0.5)
    grid = np.stack([gu.ravel(), gv.ravel(), np.ones(n * n)])
    grid.setflags(write=False)
    return grid


def _np(a: Any) -> np.ndarray:
    return a.numpy() if hasattr(a, "numpy") and not isinstance(a, np.ndarray) else np.asarray(a)
