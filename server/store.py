"""Scenes on disk: one safetensors file per scene (``codec.encode_frames``), written atomically.

Files are named by the scene's content address, and the id is validated (32 lowercase hex digits)
before any path is built from it, so no request can name a file outside the store. A file is
checked on load: its frames must hash to its name, otherwise it is set aside as corrupt.
"""

from __future__ import annotations

import json
import logging
import os
import re
import struct
import tempfile
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import safetensors.numpy

from puzzles_warp import codec
from puzzles_warp.errors import InputError
from puzzles_warp.types import Frame

log = logging.getLogger("puzzles_warp.server")

SCENE_ID_RE = re.compile(r"^[0-9a-f]{32}$")
_SUFFIX = ".safetensors"
_TMP_PREFIX = ".tmp-"


def is_scene_id(scene_id: Any) -> bool:
    """True for a well-formed id: ``codec.scene_id``'s 32 lowercase hex digits."""
    return isinstance(scene_id, str) and SCENE_ID_RE.fullmatch(scene_id) is not None


class SceneStore:
    """A directory of scenes.

    Several processes may share one store (HTTP worker processes): writes are atomic renames, a
    reader sees a complete file or none, and a delete by one process is seen by the others' next
    ``exists``.

    Args:
        root: the directory (created if missing).
        clean: remove leftover temporary files of an interrupted write. Only the store's single owner
            may (the supervisor, once, with several HTTP workers): in a shared store another process's
            write in progress is such a file.
    """

    def __init__(self, root: Path | str, *, clean: bool = True):
        self.root = Path(root).expanduser().resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        if not clean:
            return
        for p in self.root.glob(_TMP_PREFIX + "*"):
            try:
                p.unlink()
            except OSError:
                pass

    def path(self, scene_id: str) -> Path:
        if not is_scene_id(scene_id):
            raise ValueError(f"not a scene id: {scene_id!r}")
        return self.root / f"{scene_id}{_SUFFIX}"

    def exists(self, scene_id: str) -> bool:
        return self.path(scene_id).is_file()

    def ids(self) -> list[str]:
        return sorted(p.name[: -len(_SUFFIX)] for p in self.root.glob("*" + _SUFFIX) if is_scene_id(p.name[: -len(_SUFFIX)]))

    def save(self, scene_id: str, frames: list[Frame], *, encoded: bytes | None = None) -> None:
        """Write the frames (float32 depth) to a temporary file, fsync, then rename over the target:
        readers see either no file or the complete one (``encoded``: the frames' encoding, when the
        caller made it already)."""
        target = self.path(scene_id)
        data = codec.encode_frames(frames) if encoded is None else encoded
        fd, tmp = tempfile.mkstemp(prefix=_TMP_PREFIX, dir=self.root)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, target)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise
        try:
            dfd = os.open(self.root, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError:
            pass

    def ensure(self, scene_id: str, frames: list[Frame]) -> bool:
        """Store the frames unless their file holds them already; True when it wrote.

        A file that does not hold them (truncated or corrupted on the disk, or unreadable) is
        replaced, so that uploading the scene again repairs it: a corrupt file is only found when
        it is loaded, which may be after a restart. The check reads the file once and compares it
        with the upload's encoding, which is cheap beside the upload's own decoding.

        Raises:
            OSError: the file could not be written (ENOSPC, EROFS, ...).
        """
        data = codec.encode_frames(frames)
        try:
            held = self.path(scene_id).read_bytes()
        except FileNotFoundError:
            pass
        except OSError as e:
            log.warning("stored scene %s could not be read (%s); writing it again", scene_id, e)
        else:
            if _same_frames_file(held, data):
                return False
            log.warning("stored scene %s does not hold its frames (%d bytes, %d expected); writing it again",
                        scene_id, len(held), len(data))
        self.save(scene_id, frames, encoded=data)
        return True

    def load(self, scene_id: str, *, max_frames: int, max_pixels: int) -> list[Frame] | None:
        """The scene's frames, or ``None`` if it is not stored (or its file is corrupt).

        Raises:
            OSError: the file is there but could not be read (EACCES, EIO, ...).
        """
        path = self.path(scene_id)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            return None
        try:
            frames = codec.decode_frames(data, max_frames=max_frames, max_pixels=max_pixels)
        except InputError as e:
            self._set_aside(path, f"does not decode ({e.message})")
            return None
        if _stored_scene_id(data) != scene_id:
            self._set_aside(path, "does not hash to its name")
            return None
        return frames

    def summary(self, scene_id: str) -> dict | None:
        """Sizes of a stored scene from its safetensors header alone (no tensor is read)."""
        path = self.path(scene_id)
        try:
            with path.open("rb") as f:
                (n,) = struct.unpack("<Q", f.read(8))
                header = json.loads(f.read(min(n, 1 << 24)))
            num_frames, height, width = header["rgb"]["shape"][:3]
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError, TypeError, struct.error):
            return None
        return {"num_frames": int(num_frames), "height": int(height), "width": int(width)}

    def delete(self, scene_id: str) -> bool:
        """Remove the scene's file; False when there was none.

        Raises:
            OSError: it could not be removed (EROFS, EACCES, ...); the file is still there.
        """
        try:
            self.path(scene_id).unlink()
            return True
        except FileNotFoundError:
            return False

    def _set_aside(self, path: Path, why: str) -> None:
        log.error("stored scene %s %s; renamed to .corrupt", path.name, why)
        try:
            os.replace(path, path.with_suffix(".corrupt"))
        except OSError:
            pass


def _same_frames_file(held: bytes, data: bytes) -> bool:
    """Whether two safetensors files hold the same tensors and metadata: equal bytes after equal
    headers. The headers are compared as JSON, since safetensors writes its metadata map in hash
    order (two processes may write one scene's header with its keys in another order)."""
    if held == data:
        return True
    if len(held) != len(data) or held[:8] != data[:8]:
        return False
    (n,) = struct.unpack("<Q", data[:8])
    if held[8 + n:] != data[8 + n:]:
        return False
    try:
        return json.loads(held[8:8 + n]) == json.loads(data[8:8 + n])
    except ValueError:
        return False


def _stored_scene_id(data: bytes) -> str:
    """Content address of a stored (already decoded once) frames file, from its tensors as written.

    Hashing the arrays as stored, rather than the frames after ``decode_frames`` validated them
    again, keeps the check exact even where validation is not bit-idempotent (pose rotations are
    re-projected onto SO(3) on every validation).
    """
    t = safetensors.numpy.load(data)
    n, h, w = t["rgb"].shape[:3]
    K = np.broadcast_to(t["K"], (n, 3, 3)) if t["K"].ndim == 2 else t["K"]
    pose = t.get("camera_pose")
    frames = [
        SimpleNamespace(height=h, width=w, rgb=t["rgb"][i], depth=t["depth"][i], K=K[i],
                        pose=np.eye(4, dtype=np.float32) if pose is None else pose[i])
        for i in range(n)
    ]
    return codec.scene_id(frames)
