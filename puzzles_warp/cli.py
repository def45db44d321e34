"""Command line: ``puzzles-warp augment | demo | serve``.

``augment`` makes a clip from RGB-D images on disk, ``demo`` from the built-in procedural scene
(``--serve``: through the HTTP service and the client), ``serve`` starts the HTTP service
(``puzzles_warp.server``, imported only by those two commands: the library itself never depends
on the server). Errors print one line ``error: ...`` and exit 2.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from .camera import real_dtype
from .errors import InputError

if TYPE_CHECKING:
    from .params import ClipParams


class CliError(Exception):
    """A user-facing failure: printed as one line, exit status 2."""


class _Parser(argparse.ArgumentParser):
    """argparse with the CLI's error contract: one ``error: ...`` line and status 2, no usage dump."""

    def error(self, message: str):
        raise CliError(f"{self.prog}: {message}")


def _augmentor(device: str):
    from .pipeline import Augmentor

    try:
        return Augmentor(None if device == "auto" else device)
    except (ValueError, RuntimeError) as e:
        raise CliError(f"--device {device}: {e}") from None


def _size(text: str) -> tuple[int, int]:
    """Parse ``WxH`` (e.g. ``224x224``, ``320x240``) into ``(H, W)``."""
    try:
        w, h = text.lower().split("x")
        w, h = int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 224x224 (WIDTHxHEIGHT), got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"size must be positive, got {text!r}")
    return h, w


def read_image(path: str) -> np.ndarray:
    """Read a colour image as RGB uint8 (8-bit or 16-bit files; 16-bit is scaled down)."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise CliError(f"{path}: no such file")
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CliError(f"{path}: not a readable image")
    if img.dtype == np.uint16:
        img = (img / 257.0 + 0.5).astype(np.uint8)
    if img.dtype != np.uint8:
        raise CliError(f"{path}: unsupported colour dtype {img.dtype}")
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[:, :, :3]
    return np.ascontiguousarray(img[:, :, ::-1])


def read_depth(path: str, depth_scale: float) -> np.ndarray:
    """Read depth: a 16-bit PNG/TIFF (value / depth_scale) or a float ``.npy`` (already in units)."""
    import cv2

    p = Path(path)
    if not p.is_file():
        raise CliError(f"{path}: no such file")
    if p.suffix.lower() == ".npy":
        try:
            d = np.load(str(p), allow_pickle=False)
        except (ValueError, OSError) as e:
            raise CliError(f"{path}: not a readable .npy array ({e})") from None
        if d.ndim != 2 or not real_dtype(d.dtype):
            raise CliError(f"{path}: depth .npy must be a 2-D integer or float array, got {d.dtype} {d.shape}")
        # Integer arrays hold raw sensor units like a 16-bit PNG; float arrays are already in units.
        return d.astype(np.float32) / np.float32(depth_scale) if np.issubdtype(d.dtype, np.integer) else d.astype(np.float32)
    raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise CliError(f"{path}: not a readable image")
    if raw.ndim != 2:
        raise CliError(f"{path}: depth image must have one channel, got shape {raw.shape}")
    if raw.dtype not in (np.uint16, np.uint8, np.float32):
        raise CliError(f"{path}: unsupported depth dtype {raw.dtype}")
    if raw.dtype == np.float32:
        return raw  # a float image (TIFF/EXR) already holds depth in units, like a float .npy
    return raw.astype(np.float32) / np.float32(depth_scale)


def read_pose(path: str) -> np.ndarray:
    """Camera-to-world pose from text: 16 numbers (4x4), 12 (3x4) or 7 (TUM ``tx ty tz qx qy qz qw``)."""
    p = Path(path)
    if not p.is_file():
        raise CliError(f"{path}: no such file")
    try:
        vals = np.array([float(x) for x in p.read_text().replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise CliError(f"{path}: pose file must contain numbers only") from None
    if vals.size == 16:
        return vals.reshape(4, 4)
    if vals.size == 12:
        return np.vstack([vals.reshape(3, 4), [0, 0, 0, 1]])
    if vals.size == 7:
        t, q = vals[:3], vals[3:]
        n = np.linalg.norm(q)
        if n == 0:
            raise CliError(f"{path}: zero quaternion")
        x, y, z, w = q / n
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, t
        return T
    raise CliError(f"{path}: expected 16, 12 or 7 numbers, got {vals.size}")


def _params(args) -> "ClipParams":
    from .params import ClipParams

    data = {}
    if getattr(args, "params", None):
        try:
            data = json.loads(Path(args.params).read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:  # (JSONDecodeError and UnicodeDecodeError are ValueErrors)
            raise CliError(f"{args.params}: cannot read parameters JSON ({e})") from None
        if not isinstance(data, dict):
            raise CliError(f"{args.params}: parameters JSON must be an object, got {type(data).__name__}")
    # The flags win over the file when given; the file over the flags' defaults.
    if args.views is not None or "num_views" not in data:
        data["num_views"] = 8 if args.views is None else args.views
    if args.size is not None or "resolution" not in data:
        data["resolution"] = [224, 224] if args.size is None else list(args.size)
    return ClipParams.parse(data)


def _write(clip, sources, out: Path) -> tuple[Path, Path]:
    from .codec import encode_clip
    from .contact_sheet import contact_sheet, encode_png

    try:
        out.mkdir(parents=True, exist_ok=True)
        st = out / "clip.safetensors"
        png = out / "clip.png"
        st.write_bytes(encode_clip(clip))
        png.write_bytes(encode_png(contact_sheet(clip, sources)))
    except OSError as e:
        raise CliError(f"{out}: cannot write output ({e.strerror or e})") from None
    return st, png


def _summary(clip, elapsed: float) -> str:
    views = clip.views
    rot = sum(1 for v in views if v.meta.get("rotation"))
    fixed = sum(1 for v in views if v.meta.get("calibration") == "fixed")
    agree = min(v.meta["agreement"]["agree_fraction"] for v in views)
    return (
        f"{len(views)} views of {views[0].height}x{views[0].width} in {elapsed:.2f} s on {clip.meta.get('device')}: "
        f"{fixed} fixed-intrinsics, {rot} rotated, worst agreement with source {agree:.4f}"
    )


def cmd_augment(args) -> int:
    from .types import Frame

    n = len(args.rgb)
    if len(args.depth) != n:
        raise CliError(f"got {n} --rgb files but {len(args.depth)} --depth files")
    if args.pose and len(args.pose) != n:
        raise CliError(f"got {n} --rgb files but {len(args.pose)} --pose files")
    if n > 1 and not args.pose:
        raise CliError("several frames need a --pose file each")
    if not (math.isfinite(args.depth_scale) and args.depth_scale > 0):
        raise CliError("--depth-scale must be a positive finite number")
    K = np.array([[args.fx, 0, args.cx], [0, args.fy, args.cy], [0, 0, 1]], dtype=np.float64)
    frames = []
    for i in range(n):
        rgb = read_image(args.rgb[i])
        depth = read_depth(args.depth[i], args.depth_scale)
        if depth.shape != rgb.shape[:2]:
            raise CliError(f"{args.depth[i]}: depth is {depth.shape[1]}x{depth.shape[0]}, colour is {rgb.shape[1]}x{rgb.shape[0]}")
        pose = read_pose(args.pose[i]) if args.pose else None
        try:
            frames.append(Frame(rgb=rgb, depth=depth, K=K, camera_pose=pose))
        except InputError as e:
            raise CliError(f"frame {i}: {e.message}") from None
    params = _params(args)
    aug = _augmentor(args.device)
    t0 = time.perf_counter()
    clip = aug.augment(frames, params, args.seed)
    elapsed = time.perf_counter() - t0
    st, png = _write(clip, frames, Path(args.output))
    print(_summary(clip, elapsed))
    print(f"wrote {st}")
    print(f"wrote {png}")
    return 0


def _demo_via_service(frames, params, args):
    """Start the service on a free loopback port, upload the frames with the client, fetch a clip."""
    from .client import Client
    from .server.process import ServerProcess  # the demo of the service reaches the server package

    server = ServerProcess(["--device", args.device])
    print(f"starting the service at {server.url} (log: {server.log_path}) ...", flush=True)
    try:
        server.start()
    except (RuntimeError, TimeoutError) as e:
        raise CliError(f"the service did not start: {str(e).splitlines()[0]}") from None
    try:
        with Client(server.url) as client:
            scene_id = client.upload_scene(frames)
            print(f"uploaded the scene as {scene_id}")
            t0 = time.perf_counter()
            clip = client.clip(scene_id, args.seed, params)
            return clip, time.perf_counter() - t0
    finally:
        server.stop()


def cmd_demo(args) -> int:
    from .samples import sample_frames

    frames = sample_frames(args.frames, 480, 640, kind="orbit", seed=0)
    params = _params(args)
    if args.serve:
        clip, elapsed = _demo_via_service(frames, params, args)
    else:
        aug = _augmentor(args.device)
        t0 = time.perf_counter()
        clip = aug.augment(frames, params, args.seed)
        elapsed = time.perf_counter() - t0
    st, png = _write(clip, frames, Path(args.output))
    print(f"built-in sample scene: {len(frames)} frame(s) of 640x480 from a procedural textured room")
    print(_summary(clip, elapsed))
    print(f"wrote {st}")
    print(f"wrote {png}")
    return 0


def cmd_serve(argv: Sequence[str]) -> int:
    from .server.run import main as serve_main  # the one place the library reaches the server

    return int(serve_main(list(argv)) or 0)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="puzzles-warp", description="Puzzles augmentation on NVIDIA Warp.")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    def clip_options(p):
        p.add_argument("--views", type=int, default=None, help="views per clip (default: --params' num_views, else 8)")
        p.add_argument("--size", type=_size, default=None,
                       help="view size WIDTHxHEIGHT (default: --params' resolution, else 224x224)")
        p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
        p.add_argument("--params", help="JSON file with further ClipParams fields")
        p.add_argument("--device", default="auto", help="auto (first CUDA device, else cpu), cpu, cuda:0, ...")

    a = sub.add_parser("augment", help="make a clip from RGB-D images on disk")
    a.add_argument("--rgb", nargs="+", required=True, help="colour image(s) (PNG/JPEG)")
    a.add_argument("--depth", nargs="+", required=True, help="depth image(s): 16-bit PNG (see --depth-scale) or float .npy")
    a.add_argument("--depth-scale", type=float, default=1000.0, help="raw depth units per metre (default 1000)")
    for name in ("fx", "fy", "cx", "cy"):
        a.add_argument(f"--{name}", type=float, required=True)
    a.add_argument("--pose", nargs="+", help="camera-to-world pose file(s): 4x4, 3x4 or TUM 'tx ty tz qx qy qz qw'")
    a.add_argument("-o", "--output", default="out", help="output folder (default out/)")
    clip_options(a)
    a.set_defaults(func=cmd_augment)

    d = sub.add_parser("demo", help="make a clip from the built-in procedural scene")
    d.add_argument("--frames", type=int, default=1, help="frames of the sample trajectory (1: Image-to-Clips)")
    d.add_argument("-o", "--output", default="puzzles-warp-demo", help="output folder (default puzzles-warp-demo/)")
    d.add_argument("--serve", action="store_true",
                   help="go through the HTTP service: start it on a free loopback port, upload the scene, fetch the clip")
    clip_options(d)
    d.set_defaults(func=cmd_demo)

    sub.add_parser("serve", help="run the HTTP service (see `puzzles-warp serve --help`)", add_help=False)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "serve":
        return cmd_serve(argv[1:])
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if getattr(args, "frames", 1) < 1:
            raise CliError("--frames must be at least 1")
        return args.func(args)
    except (CliError, InputError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
