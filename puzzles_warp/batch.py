"""Clips of one pipeline call whose images are still on the device.

A trainer on the same GPU takes them as torch tensors without any copy (:meth:`ClipBatch.torch`);
the service and host users take :class:`~puzzles_warp.types.Clip` objects (:meth:`ClipBatch.clips`),
made with one device-to-host copy per batch into reused page-locked memory.

Convention:
    Views of all clips are stacked in clip order: the views of clip ``c`` are rows
    ``offsets[c]:offsets[c + 1]``. ``K`` ``[V, 3, 3]`` and ``camera_pose`` ``[V, 4, 4]``
    (camera-to-world) float32; depth z, 0 = invalid; ``valid == depth > 0``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Callable

import numpy as np
import warp as wp

from .types import Clip

if TYPE_CHECKING:
    from .pipeline import _Plan
    from .staging import PinnedPool


class ClipBatch:
    """Views of several clips, images resident on the pipeline's device.

    Attributes:
        rgb: ``[V, H, W]`` ``wp.vec3ub`` device array (``[V, H, W, 3]`` uint8 as torch/NumPy).
        depth: ``[V, H, W]`` float32 device array, 0 = invalid.
        valid: ``[V, H, W]`` bool device array.
        K: ``[V, 3, 3]`` float32 host array.
        camera_pose: ``[V, 4, 4]`` float32 host array, camera-to-world.
        offsets: ``[C + 1]`` int64: clip ``c`` has views ``offsets[c]:offsets[c + 1]``.
        seeds: the clips' seeds.
        mode: ``"image_to_clips"`` or ``"clips_to_clips"``.
    """

    def __init__(self, plan: "_Plan", out: dict[str, Any], mode: str, pool: "PinnedPool | None"):
        self._plan, self._out, self._pool = plan, out, pool
        self.rgb, self.depth, self.valid = out["rgb"], out["depth"], out["valid"]
        self.K = plan.K_final
        self.camera_pose = plan.pose_out
        self.offsets = plan.offsets
        self.seeds = [s.seed for s in plan.specs]
        self.mode = mode

    @classmethod
    def empty(cls, device, resolution: tuple[int, int], mode: str) -> "ClipBatch":
        """A batch of no clips (a call with no seeds)."""
        self = cls.__new__(cls)
        H, W = resolution
        self._plan, self._pool = None, None
        self.rgb = wp.empty((0, H, W), dtype=wp.vec3ub, device=device)
        self.depth = wp.empty((0, H, W), dtype=wp.float32, device=device)
        self.valid = wp.empty((0, H, W), dtype=wp.bool, device=device)
        self.K = np.zeros((0, 3, 3), np.float32)
        self.camera_pose = np.zeros((0, 4, 4), np.float32)
        self.offsets = np.zeros(1, np.int64)
        self.seeds = []
        self.mode = mode
        return self

    def __len__(self) -> int:
        return len(self.seeds)

    @property
    def num_views(self) -> int:
        """Views over all clips."""
        return int(self.offsets[-1])

    @property
    def device(self) -> wp.context.Device:
        return self.rgb.device

    def torch(self) -> dict[str, Any]:
        """The batch as torch tensors on its device: ``rgb`` ``[V, H, W, 3]`` uint8, ``depth``,
        ``valid`` (zero-copy views of the device arrays), ``K``, ``camera_pose`` and ``offsets``
        (small, copied). On CUDA, Warp's work on the batch has finished when this returns, so
        the tensors may be read on any torch stream."""
        import torch

        if self.device.is_cuda:
            wp.synchronize_stream(wp.get_stream(self.device))
        dev = wp.device_to_torch(self.device)
        V, H, W = self.depth.shape
        return {
            "rgb": wp.to_torch(self.rgb, requires_grad=False).reshape(V, H, W, 3),
            "depth": wp.to_torch(self.depth, requires_grad=False),
            "valid": wp.to_torch(self.valid, requires_grad=False),
            # Copies, also on the CPU: the plan keeps using its arrays.
            "K": torch.tensor(self.K, device=dev),
            "camera_pose": torch.tensor(self.camera_pose, device=dev),
            "offsets": torch.tensor(self.offsets, device=dev),
        }

    def to_dust3r_views(self, dataset: str = "puzzles", label: str | None = None) -> list[list[dict]]:
        """Per clip, its DUSt3R view dicts as torch tensors on the batch's device (no host copy):
        the fields of :meth:`Clip.to_dust3r_views` (``img`` ``(3, H, W)`` float32 in ``[-1, 1]``,
        ``depthmap``, ``camera_intrinsics``, ``camera_pose`` camera-to-world, ``pts3d`` world
        (computed on the device, float32), ``valid_mask``, ``true_shape`` int32, ``dataset``,
        ``label``, ``instance``).

        Convention:
            Pixel ``(u, v)`` centred at ``(u, v)``; ``pts3d = R (z K^-1 [u, v, 1]) + t`` with the
            view's camera-to-world ``[R | t]``; 0 where depth is invalid.
        """
        import torch

        if len(self) == 0:
            return []
        from . import kernels

        V, H, W = self.depth.shape
        # World points by the project's unproject kernel, on the device (0 where depth is invalid).
        pts_w = kernels.unproject(self.depth, self.K, self.camera_pose, device=self.device)
        t = self.torch()
        rgb = t["rgb"].permute(0, 3, 1, 2).to(torch.float32)
        # A divisor given as a Python number is applied as a multiplication by its reciprocal on
        # CUDA (1 ulp off NumPy's division); a 0-d tensor on the device is a true division, so the
        # images equal the host views' bit for bit.
        img = (rgb / torch.tensor(127.5, dtype=torch.float32, device=rgb.device) - 1.0).contiguous()
        z = t["depth"]
        K, T = t["K"], t["camera_pose"]
        pts = wp.to_torch(pts_w, requires_grad=False).reshape(V, H, W, 3)
        shape = torch.tensor([H, W], dtype=torch.int32, device=z.device)
        out = []
        name = label if label is not None else "clip"
        for c, seed in enumerate(self.seeds):
            views = []
            for i, g in enumerate(range(int(self.offsets[c]), int(self.offsets[c + 1]))):
                views.append({
                    "img": img[g], "depthmap": z[g], "camera_intrinsics": K[g], "camera_pose": T[g],
                    "pts3d": pts[g], "valid_mask": t["valid"][g], "true_shape": shape.clone(),
                    "dataset": dataset, "label": name, "instance": f"{seed}_{i}",
                })
            out.append(views)
        return out

    def host_arrays(self) -> dict[str, np.ndarray]:
        """``rgb`` ``[V, H, W, 3]``, ``depth``, ``valid`` on the host: views without a copy on the
        CPU; one copy into pooled page-locked memory per batch from a CUDA device."""
        return self._host()[0]

    def _host(self, extra: list[wp.array] = (), skip: frozenset = frozenset()) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        """The images on the host (but those named in ``skip``), and ``extra`` device arrays with
        them (one transfer, one sync)."""
        names = [n for n in _IMAGES if n not in skip]
        arrays = [getattr(self, n) for n in names] + list(extra)
        # The pool exists on CUDA devices only (Augmentor).
        host = self._pool.to_host(arrays) if self._pool is not None else [a.numpy() for a in arrays]
        V, H, W = self.depth.shape
        images = {n: (h.reshape(V, H, W, 3) if n == "rgb" else h) for n, h in zip(names, host)}
        return images, host[len(names):]

    def _place(self, into: Callable[[int, tuple[int, int, int]], dict[str, np.ndarray] | None]) -> list[dict[str, np.ndarray] | None]:
        """Queue each clip's images into the host arrays ``into`` gives for it (see :meth:`clips`)."""
        V, H, W = self.depth.shape
        offsets = self.offsets.tolist()
        dev = self.device
        placed: list[dict[str, np.ndarray] | None] = []
        for c in range(len(self.seeds)):
            v0, v1 = offsets[c], offsets[c + 1]
            dest = into(c, (v1 - v0, H, W))
            if not dest:
                placed.append(None)
                continue
            for name, dst in dest.items():
                if name not in _IMAGES:
                    raise ValueError(f"clip {c}: no image {name!r} to place (one of {list(_IMAGES)})")
                src = getattr(self, name)
                want = (v1 - v0, H, W, 3) if name == "rgb" else (v1 - v0, H, W)
                dt = _IMAGES[name]
                if dst.shape != want or dst.dtype != dt or not dst.flags.c_contiguous or not dst.flags.writeable:
                    raise ValueError(f"clip {c}'s {name!r} destination must be a writable C-contiguous "
                                     f"{dt.name} array of shape {want}, got {dst.dtype} {dst.shape}")
                n = (v1 - v0) * H * W
                if not n:
                    continue
                if dev.is_cuda:
                    # Straight from the device into the caller's memory: a DMA when it is page-locked.
                    target = wp.array(ptr=dst.ctypes.data, dtype=src.dtype, shape=(n,), device="cpu")
                    wp.copy(target, src, 0, v0 * H * W, n)
                else:
                    host = src.numpy()
                    np.copyto(dst, host[v0:v1].reshape(want))
            placed.append(dest)
        return placed

    def clips(self, into: Callable[[int, tuple[int, int, int]], dict[str, np.ndarray] | None] | None = None) -> list[Clip]:
        """Host clips with their metadata; each clip's arrays are slices of the batch's.

        Args:
            into: ``into(c, (M, H, W))`` may return, for clip ``c`` of ``M`` views, host arrays to put some of its
                images in, by name: ``rgb`` ``[M, H, W, 3]`` uint8, ``depth`` ``[M, H, W]`` float32,
                ``valid`` ``[M, H, W]`` bool (writable, C-contiguous); that clip's views are then
                slices of them. From a CUDA device, page-locked memory (e.g. registered with
                ``cuMemHostRegister``) takes the copy straight, without the pool's staging copy:
                the service puts a clip's images where its response body holds them. None (or an
                empty dict): the batch's pooled arrays.
        """
        if self._plan is None:
            return []
        placed = None
        pending = self._out.get("pending", [])
        try:
            if into is not None:
                placed = self._place(into)
            skip = frozenset()
            if placed and all(p is not None for p in placed):
                # What every clip has placed stays out of the pool's copy.
                skip = frozenset.intersection(*(frozenset(p) for p in placed))
            # The passes' agreement statistics leave the device with the images.
            images, stats = self._host([st for _, st, _ in pending], skip)
        finally:
            # Placed copies write into the caller's memory: done before it is read or reused, also
            # when a later step failed (the pool's copy may also have had nothing to copy).
            if into is not None and self.device.is_cuda:
                wp.synchronize_device(self.device)
        out = {**self._out, **images, "pending": [(idx, st, kind) for (idx, _, kind), st in zip(pending, stats)],
               "placed": placed}
        clips = self._plan.clips(out)
        for c in clips:
            c.meta["mode"] = self.mode
        return clips


_IMAGES = {"rgb": np.dtype(np.uint8), "depth": np.dtype(np.float32), "valid": np.dtype(np.bool_)}
"""The images a batch can place in its caller's memory, and their host dtypes."""
