"""puzzles-warp: Puzzles augmentation (Image-to-Clips, Clips-to-Clips) on NVIDIA Warp."""

from ._version import __version__

__all__ = ["__version__"]
