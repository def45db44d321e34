"""The FastAPI augmentation service: ``create_app(settings)``, ``Settings``; run it with
``python -m puzzles_warp.server`` (or ``puzzles-warp serve``). See server/README.md."""

from .app import create_app
from .settings import Settings

__all__ = ["Settings", "create_app"]
