"""puzzles-warp: Puzzles augmentation (Image-to-Clips, Clips-to-Clips) on NVIDIA Warp.

Public API::

    from puzzles_warp import Frame, ClipParams, Augmentor, Clip
    aug = Augmentor()                       # first CUDA device, else CPU
    clip = aug.image_to_clip(frame, ClipParams(num_views=8, resolution=(224, 224)), seed=0)
"""

from ._version import __version__
from .batch import ClipBatch
from .errors import InputError
from .params import ClipParams
from .pipeline import Augmentor
from .scene import Scene
from .types import Clip, Frame, View

__all__ = ["Augmentor", "Clip", "ClipBatch", "ClipParams", "Frame", "InputError", "Scene", "View", "__version__"]
