"""Warp kernels of puzzles-warp: batched, array in, array out, no I/O and no policy.

Each public function runs on CPU or CUDA (``device=None``: first CUDA device, else CPU), takes
NumPy or Warp arrays and has a NumPy twin in :mod:`puzzles_warp.kernels.reference` that defines
its meaning. Conventions (DESIGN.md section 1): pinhole camera with OpenCV axes, pixel ``(u, v)``
centred at ``(u, v)``, ``K`` 3x3 intrinsics, ``camera_pose`` 4x4 camera-to-world, depth is z in
metres with 0 = invalid.
"""

from ._common import resolve_device

__all__ = ["resolve_device"]
