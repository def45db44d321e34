"""NumPy twins of the Warp kernels: the definitions the kernels are tested against.

Same names and arguments as :mod:`puzzles_warp.kernels` (without ``device``), plain NumPy in and out.
"""

from .agreement import agreement_reference as agreement
from .boxes import choose_boxes_reference as choose_boxes
from .coverage import coverage_reference as coverage
from .normals import normals_reference as normals
from .overlap import overlap_matrix_reference as overlap_matrix
from .resample import resample_reference as resample
from .splat import splat_reference as splat
from .surface import count_within_reference as count_within
from .surface import resolve_surface_reference as resolve_surface
from .surface import surface_planes_reference as surface_planes
from .unproject import unproject_reference as unproject

__all__ = ["agreement", "choose_boxes", "count_within", "coverage", "normals", "overlap_matrix", "resample", "resolve_surface", "splat", "surface_planes", "unproject"]
