"""Built-in procedural RGB-D scene: exact ground truth for tests and the input of ``puzzles-warp demo``.

A textured room (floor, ceiling, four walls: an axis-aligned box seen from inside) holds a few
boxes, some rotated about the vertical axis, one stacked on another, so that views have depth
discontinuities and occlusions. Frames are rendered by exact analytic ray casting (NumPy,
vectorised over pixels); the scene also answers exactly how far a world point is from the nearest
surface, which is what the consistency tests of the augmentation check against.

Convention:
    World frame: y points **down** (gravity +y), units metres; the floor is the plane
    ``y = +1.5``, the ceiling ``y = -1.5``, the walls ``x = +-3`` and ``z = +-3``. A camera with the
    identity camera-to-world pose stands at the room centre and looks level along +z with OpenCV
    axes (x right, y down, z forward). Pixel ``(u, v)`` (column, row) has its centre at ``(u, v)``;
    its ray in camera coordinates is ``((u - cx) / fx, (v - cy) / fy, 1)``, so the ray parameter of
    a hit is its z-depth. ``K`` is 3x3 float32 zero-skew, poses are 4x4 float32 camera-to-world,
    depth is float32 z-depth in metres with 0 = invalid, rgb is uint8 RGB.

Texture colour is a pure function of the world point (a per-surface procedural pattern with smooth
edges, times a constant per-face shade), so the same surface point has the same colour in every
frame, up to one level of uint8 rounding.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SampleScene", "intrinsics", "trajectory", "sample_frames", "sample_arrays"]

ROOM_HALF = np.array([3.0, 1.5, 3.0])
"""Half extents of the room (x, y, z) in metres; the room is centred on the world origin."""

FLOOR_Y = float(ROOM_HALF[1])

MAX_RANGE = 6.0
"""With ``holes=True``, depth beyond this many metres is invalid (a structured-light sensor's range)."""

GRAZING_COS = 0.2
"""With ``holes=True``, pixels whose ray meets the surface with ``|cos| <`` this may drop out."""

SHADOW_RATIO = 1.03
"""With ``holes=True``, a pixel more than 3 % farther than a 4-neighbour is in the occlusion shadow."""

# Boxes keep their footprint (bounding circle in x-z) inside this annulus around the room centre:
# orbit and loop cameras move outside it, the "cut" cameras stand inside the inner disc.
_BOX_RING = (0.55, 1.65)

# Light direction (towards the light, y down: the light is above) for a constant per-face shade.
_LIGHT = np.array([0.35, -1.0, -0.45]) / np.linalg.norm([0.35, -1.0, -0.45])

# Face f of a body lies on local axis f // 2, on its + side when f is odd. The texture coordinates
# (s, t) of a face are the local coordinates along these two axes (walls: t is the vertical one).
_FACE_ST_AXES = ((2, 1), (0, 2), (0, 1))


# --------------------------------------------------------------------------------------------------
# Procedural texture building blocks (float32, vectorised, deterministic integer hashing)
# --------------------------------------------------------------------------------------------------


def _mix_u32(h: np.ndarray) -> np.ndarray:
    """Integer avalanche on uint32 arrays (wrapping arithmetic; NumPy does not warn for arrays)."""
    h = h ^ (h >> np.uint32(16))
    h = h * np.uint32(0x7FEB352D)
    h = h ^ (h >> np.uint32(15))
    h = h * np.uint32(0x846CA68B)
    return h ^ (h >> np.uint32(16))


def _key(*parts: int) -> int:
    """Combine non-negative integers (seed, surface, channel) into one uint32 hashing key."""
    h = np.array([0x9E3779B9], dtype=np.uint32)
    for p in parts:
        p = int(p)
        while True:  # every 32-bit word of a large seed counts
            h = _mix_u32(h ^ np.array([p & 0xFFFFFFFF], dtype=np.uint32))
            p >>= 32
            if p == 0:
                break
    return int(h[0])


def _hash01(ix: np.ndarray, iy: np.ndarray, key: int) -> np.ndarray:
    """Uniform [0, 1) float32 value of integer lattice points (ix, iy) under ``key``."""
    hx = ix.astype(np.int64).astype(np.uint32) * np.uint32(0x9E3779B1)
    hy = iy.astype(np.int64).astype(np.uint32) * np.uint32(0x85EBCA77)
    h = _mix_u32(hx ^ _mix_u32(hy ^ np.uint32(key)))
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def _value_noise(x: np.ndarray, y: np.ndarray, key: int) -> np.ndarray:
    """Smooth (C2, quintic-interpolated) lattice value noise in [0, 1], unit lattice spacing.

    Lattice values are ``_hash01(ix, iy, key)``; the row hashes are shared by the two corners of
    each row, which is most of the cost.
    """
    fx0 = np.floor(x)
    fy0 = np.floor(y)
    fx = (x - fx0).astype(np.float32)
    fy = (y - fy0).astype(np.float32)
    ix = fx0.astype(np.int64).astype(np.uint32)
    iy = fy0.astype(np.int64).astype(np.uint32)
    ux = fx * fx * fx * (fx * (fx * 6 - 15) + 10)
    uy = fy * fy * fy * (fy * (fy * 6 - 15) + 10)
    k = np.uint32(key)
    hx0 = ix * np.uint32(0x9E3779B1)
    hx1 = hx0 + np.uint32(0x9E3779B1)  # (ix + 1) * c, wrapping
    hy0 = iy * np.uint32(0x85EBCA77)
    row0 = _mix_u32(hy0 ^ k)
    row1 = _mix_u32((hy0 + np.uint32(0x85EBCA77)) ^ k)
    scale = np.float32(1.0 / (1 << 24))
    shift = np.uint32(8)
    a = (_mix_u32(hx0 ^ row0) >> shift).astype(np.float32) * scale
    b = (_mix_u32(hx1 ^ row0) >> shift).astype(np.float32) * scale
    c = (_mix_u32(hx0 ^ row1) >> shift).astype(np.float32) * scale
    d = (_mix_u32(hx1 ^ row1) >> shift).astype(np.float32) * scale
    top = a + (b - a) * ux
    bottom = c + (d - c) * ux
    return top + (bottom - top) * uy


def _fbm(x: np.ndarray, y: np.ndarray, key: int, scales: tuple[float, ...]) -> np.ndarray:
    """Sum of value-noise octaves with cell sizes ``scales`` (metres), amplitude ~ size, in [0, 1]."""
    total = np.zeros(x.shape, np.float32)
    norm = 0.0
    for i, sc in enumerate(scales):
        amp = sc ** 0.6
        total += np.float32(amp) * _value_noise(x / sc, y / sc, key + 7919 * i)
        norm += amp
    return total / np.float32(norm)


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0).astype(np.float32)
    return t * t * (3 - 2 * t)


def _line_dist(x: np.ndarray, period: float) -> np.ndarray:
    """Distance (same units as x) to the nearest multiple of ``period``."""
    q = x / period
    return (np.abs(q - np.round(q)) * period).astype(np.float32)


def _soft_square(x: np.ndarray, period: float, edge: float) -> np.ndarray:
    """Square wave in [0, 1] (1 on the first half period) with smooth edges ``edge`` metres wide."""
    q = np.mod(x / period - 0.25, 1.0)
    signed = (np.abs(q - 0.5) - 0.25) * period  # metres to the nearest edge, > 0 where the wave is 1
    return _smoothstep(-edge, edge, signed)


def _lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Blend colours: ``a``, ``b`` [3] or [n, 3], ``w`` [n]."""
    return a + (b - a) * w[:, None]


@dataclass
class _Material:
    """A surface's texture: pattern kind, palette (rows are RGB in [0, 1]), hashing key, sizes."""

    kind: str
    palette: np.ndarray
    key: int
    size: float = 0.3
    shade: float = 1.0
    windows: list[tuple[float, float, float, float]] = field(default_factory=list)


def _tex_planks(s, t, m: _Material):
    """Wooden planks along s, staggered seams, stretched grain noise."""
    width, length = m.size, 1.3
    row = t / width
    r = np.floor(row)
    offset = _hash01(r, np.zeros_like(r), m.key) * length
    along = (s + offset) / length
    plank = np.floor(along)
    tone = _hash01(plank, r, m.key + 1)
    d = np.minimum(_line_dist(t, width), _line_dist(s + offset, length))
    gap = 1 - _smoothstep(0.004, 0.012, d)
    grain = _fbm(s / 0.5, t / 0.035 + tone * 50, m.key + 2, (1.0, 0.4))
    base = _lerp(m.palette[0], m.palette[1], 0.55 * tone + 0.45 * grain)
    return _lerp(base, m.palette[2], gap)


def _tex_panels(s, t, m: _Material):
    """Ceiling panels in a frame grid, with a fine perforation-like noise."""
    d = np.minimum(_line_dist(s, m.size), _line_dist(t, m.size))
    frame = 1 - _smoothstep(0.02, 0.035, d)
    fine = _fbm(s, t, m.key, (0.6, 0.05))
    panel = _lerp(m.palette[0], m.palette[1], fine)
    return _lerp(panel, m.palette[2], frame)


def _tex_bricks(s, t, m: _Material):
    """Running-bond bricks with mortar joints and per-brick tone."""
    bw, bh = 2.5 * m.size, m.size
    row = np.floor(t / bh)
    shift = 0.5 * bw * np.mod(row, 2)
    col = np.floor((s + shift) / bw)
    tone = _hash01(col, row, m.key)
    d = np.minimum(_line_dist(t, bh), _line_dist(s + shift, bw))
    mortar = 1 - _smoothstep(0.006, 0.014, d)
    speck = _fbm(s, t, m.key + 1, (0.25, 0.06))
    brick = _lerp(m.palette[0], m.palette[1], 0.6 * tone + 0.4 * speck)
    return _lerp(brick, m.palette[2], mortar)


def _tex_stripes(s, t, m: _Material):
    """Wallpaper: wide soft stripes, a pinstripe, and a dado band, over a colour gradient."""
    wide = _soft_square(s, m.size, 0.01)
    pin = 1 - _smoothstep(0.006, 0.012, _line_dist(s - 0.25 * m.size, m.size))
    base = _lerp(m.palette[0], m.palette[1], 0.75 * wide)
    base = _lerp(base, m.palette[2], 0.8 * pin)
    dado = _soft_square(t - 1.95, 1000.0, 0.01) * (1 - _soft_square(t - 2.1, 1000.0, 0.01))
    noise = _fbm(s, t, m.key, (0.8, 0.15))
    return _lerp(base * (0.85 + 0.3 * noise[:, None]), m.palette[2], 0.6 * dado)


def _tex_plaster(s, t, m: _Material):
    """Painted plaster: cloudy multi-scale noise and a soft harlequin (diamond) pattern."""
    a = _soft_square(s + t, m.size, 0.015)
    b = _soft_square(s - t, m.size, 0.015)
    diamond = a + b - 2 * a * b
    cloud = _fbm(s, t, m.key, (1.2, 0.4, 0.12, 0.04))
    base = _lerp(m.palette[0], m.palette[1], cloud)
    return _lerp(base, m.palette[2], 0.35 * diamond)


def _tex_tiles(s, t, m: _Material):
    """Square tiles with grout and a per-tile blend of two palette colours."""
    ix = np.floor(s / m.size)
    iy = np.floor(t / m.size)
    tone = _hash01(ix, iy, m.key)
    d = np.minimum(_line_dist(s, m.size), _line_dist(t, m.size))
    grout = 1 - _smoothstep(0.005, 0.012, d)
    glaze = _fbm(s, t, m.key + 1, (0.5, 0.08))
    tile = _lerp(m.palette[0], m.palette[1], 0.7 * tone + 0.3 * glaze)
    return _lerp(tile, m.palette[2], grout)


def _tex_checker(s, t, m: _Material):
    """Smooth-edged checkerboard with a fine noise overlay."""
    a = _soft_square(s, 2 * m.size, 0.008)
    b = _soft_square(t, 2 * m.size, 0.008)
    check = a + b - 2 * a * b
    noise = _fbm(s, t, m.key, (0.3, 0.05))
    base = _lerp(m.palette[0], m.palette[1], check)
    return _lerp(base, m.palette[2], 0.35 * noise)


def _tex_diagonal(s, t, m: _Material):
    """Diagonal stripes of two colours with a thin third-colour separator."""
    x = (s + 0.6 * t)
    band = _soft_square(x, m.size, 0.01)
    sep = 1 - _smoothstep(0.006, 0.012, _line_dist(x, 0.5 * m.size))
    noise = _fbm(s, t, m.key, (0.4, 0.06))
    base = _lerp(m.palette[0], m.palette[1], band)
    base = base * (0.88 + 0.24 * noise[:, None])
    return _lerp(base, m.palette[2], sep)


def _tex_dots(s, t, m: _Material):
    """Polka dots on a hex-ish grid over a noisy background."""
    row = np.floor(t / m.size)
    shift = 0.5 * m.size * np.mod(row, 2)
    ds = _line_dist(s + shift - 0.5 * m.size, m.size)
    dt = _line_dist(t - 0.5 * m.size, m.size)
    r = np.sqrt(ds * ds + dt * dt)
    dot = 1 - _smoothstep(0.3 * m.size - 0.01, 0.3 * m.size + 0.01, r)
    noise = _fbm(s, t, m.key, (0.5, 0.1))
    base = _lerp(m.palette[0], m.palette[2], 0.4 * noise)
    return _lerp(base, m.palette[1], dot)


_TEXTURES = {
    "planks": _tex_planks,
    "panels": _tex_panels,
    "bricks": _tex_bricks,
    "stripes": _tex_stripes,
    "plaster": _tex_plaster,
    "tiles": _tex_tiles,
    "checker": _tex_checker,
    "diagonal": _tex_diagonal,
    "dots": _tex_dots,
}

_WINDOW_FRAME = 0.06  # metres of frame around the glass, and half the width of the mullions


def _window_overlay(s, t, rect, key):
    """Colour of a window (frame, mullion cross, sky with clouds) and its weight, plus a glass mask."""
    s0, s1, t0, t1 = rect
    edge = np.minimum(np.minimum(s - s0, s1 - s), np.minimum(t - t0, t1 - t))  # > 0 inside
    weight = _smoothstep(-0.006, 0.006, edge)
    sm, tm = 0.5 * (s0 + s1), 0.5 * (t0 + t1)
    bar = np.minimum(np.abs(s - sm), np.abs(t - tm)) - 0.5 * _WINDOW_FRAME
    wood = np.minimum(edge - _WINDOW_FRAME, bar)  # > 0 on glass
    glass_w = _smoothstep(-0.006, 0.006, wood)
    sky_t = np.clip((t - t0) / (t1 - t0), 0.0, 1.0).astype(np.float32)
    sky = _lerp(np.array([0.32, 0.52, 0.86], np.float32), np.array([0.75, 0.86, 0.97], np.float32), sky_t)
    cloud = _smoothstep(0.5, 0.8, _fbm(s, t, key, (0.5, 0.18, 0.06)))
    sky = _lerp(sky, np.array([0.97, 0.97, 0.98], np.float32), cloud)
    frame_col = np.array([0.93, 0.92, 0.88], np.float32)
    colour = _lerp(np.broadcast_to(frame_col, sky.shape), sky, glass_w)
    return colour, weight, wood > 0


# --------------------------------------------------------------------------------------------------
# Scene
# --------------------------------------------------------------------------------------------------


def _yaw_matrix(yaw: float) -> np.ndarray:
    """Local-to-world rotation about the vertical (y) axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _hue_rotate(rgb: np.ndarray, angle: float) -> np.ndarray:
    """Rotate colours about the grey axis (a hue shift that keeps brightness), clipped to [0, 1]."""
    n = np.ones(3) / np.sqrt(3.0)
    c, s = np.cos(angle), np.sin(angle)
    K = np.array([[0, -n[2], n[1]], [n[2], 0, -n[0]], [-n[1], n[0], 0]])
    R = c * np.eye(3) + s * K + (1 - c) * np.outer(n, n)
    return np.clip(rgb @ R.T, 0.0, 1.0)


# The demo scene (seed 0): (centre x, centre z, half x, half y, half z, yaw degrees, material).
# Boxes stand on the floor unless stacked; the fifth stands on the first.
_DEMO_BOXES = (
    (-0.70, 0.85, 0.45, 0.45, 0.30, 0.0,
     ("planks", [[0.78, 0.62, 0.42], [0.62, 0.45, 0.28], [0.30, 0.20, 0.12]], 0.15)),
    (0.85, 0.60, 0.32, 0.35, 0.28, 30.0,
     ("checker", [[0.85, 0.12, 0.10], [0.95, 0.93, 0.88], [0.20, 0.05, 0.05]], 0.1)),
    (0.80, -0.80, 0.20, 0.80, 0.22, 15.0,
     ("diagonal", [[0.45, 0.20, 0.62], [0.98, 0.80, 0.20], [0.10, 0.08, 0.15]], 0.16)),
    (-0.85, -0.70, 0.40, 0.15, 0.28, -40.0,
     ("tiles", [[0.25, 0.62, 0.35], [0.55, 0.80, 0.45], [0.92, 0.95, 0.90]], 0.12)),
    (-0.68, 0.82, 0.22, 0.18, 0.20, 25.0,
     ("dots", [[0.10, 0.15, 0.40], [0.98, 0.55, 0.12], [0.20, 0.35, 0.65]], 0.11)),
    (0.10, 1.20, 0.20, 0.20, 0.20, 0.0,
     ("checker", [[0.12, 0.30, 0.85], [0.98, 0.88, 0.22], [0.05, 0.05, 0.15]], 0.05)),
)
_DEMO_STACK = {4: 0}  # box index -> index of the box it stands on

# Room faces, indexed as body faces: 0 x- wall, 1 x+ wall, 2 ceiling (y-), 3 floor (y+), 4 z- wall, 5 z+ wall.
_ROOM_MATERIALS = (
    ("tiles", [[0.55, 0.62, 0.70], [0.38, 0.46, 0.58], [0.90, 0.90, 0.88]], 0.3),
    ("plaster", [[0.93, 0.82, 0.55], [0.80, 0.62, 0.38], [0.98, 0.95, 0.85]], 0.9),
    ("panels", [[0.93, 0.93, 0.90], [0.80, 0.80, 0.78], [0.55, 0.55, 0.58]], 1.0),
    ("planks", [[0.66, 0.44, 0.24], [0.45, 0.28, 0.14], [0.18, 0.11, 0.06]], 0.2),
    ("stripes", [[0.18, 0.52, 0.52], [0.92, 0.88, 0.76], [0.62, 0.28, 0.22]], 0.3),
    ("bricks", [[0.72, 0.30, 0.20], [0.55, 0.22, 0.16], [0.82, 0.80, 0.74]], 0.16),
)
# Windows (s0, s1, t0, t1) in face texture coordinates (metres from the room corner; t grows down).
_ROOM_WINDOWS = {5: [(3.9, 5.3, 0.5, 1.7)], 0: [(1.2, 2.6, 0.6, 1.6)]}


class SampleScene:
    """A procedural textured room with boxes, rendered exactly by analytic ray casting.

    Args:
        seed: ``0`` is the hand-made demo scene; any other seed places the boxes (sizes, positions,
            yaw) and tints the textures deterministically from ``numpy.random.default_rng(seed)``.

    Convention:
        World y points down, metres, room ``[-3, 3] x [-1.5, 1.5] x [-3, 3]`` (floor ``y = 1.5``).
        ``render`` takes a 4x4 camera-to-world pose and a zero-skew 3x3 ``K``; pixel ``(u, v)`` has
        its centre at ``(u, v)`` and its ray ``((u - cx) / fx, (v - cy) / fy, 1)`` in camera
        coordinates, so depth is the z of the hit in the camera frame.

    Every box footprint lies in the annulus ``0.55 m <= r <= 1.65 m`` around the room centre, so the
    cameras of :func:`trajectory` (outside it, or inside the inner disc for ``"cut"``) never stand
    inside a box, whatever the seed.
    """

    def __init__(self, seed: int = 0):
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed) if self.seed else None
        boxes, stack = (self._demo_boxes() if rng is None else self._random_boxes(rng))
        centres = [np.zeros(3)]
        halves = [ROOM_HALF.copy()]
        rots = [np.eye(3)]
        for cx, cz, hx, hy, hz, yaw, _ in boxes:
            centres.append(np.array([cx, 0.0, cz]))
            halves.append(np.array([hx, hy, hz]))
            rots.append(_yaw_matrix(np.radians(yaw)))
        # Heights: boxes stand on the floor, stacked ones on top of their support (bases first).
        for i in range(len(boxes)):
            base = stack.get(i)
            bottom = FLOOR_Y if base is None else centres[base + 1][1] - halves[base + 1][1]
            centres[i + 1][1] = bottom - halves[i + 1][1]
        self._centre = np.array(centres)  # [B, 3], body 0 is the room
        self._half = np.array(halves)  # [B, 3]
        self._rot = np.array(rots)  # [B, 3, 3] local-to-world
        self._materials = self._make_materials(boxes, rng)
        # Constant per-face shade from the outward normal (boxes) or inward normal (room faces).
        for body in range(len(self._centre)):
            for face in range(6):
                axis, sign = face // 2, (1.0 if face % 2 else -1.0)
                n = self._rot[body][:, axis] * sign * (-1.0 if body == 0 else 1.0)
                self._materials[6 * body + face].shade = float(0.7 + 0.3 * max(0.0, n @ _LIGHT))

    # -- construction ------------------------------------------------------------------------------

    @staticmethod
    def _demo_boxes():
        return list(_DEMO_BOXES), dict(_DEMO_STACK)

    @staticmethod
    def _random_boxes(rng: np.random.Generator):
        """Five floor boxes in the annulus without overlapping footprints, and one stacked box."""
        inner, outer = _BOX_RING
        kinds = ["planks", "checker", "diagonal", "tiles", "checker"]
        sizes = [0.15, 0.1, 0.16, 0.12, 0.05]
        boxes: list[tuple] = []
        circles: list[tuple[float, float, float]] = []
        for i in range(5):
            tall = i == 2
            for attempt in range(400):
                shrink = 1.0 if attempt < 200 else 0.6
                hx, hz = rng.uniform(0.15, 0.42, size=2) * shrink
                r = float(np.hypot(hx, hz))
                if r > 0.5 * (outer - inner):
                    continue
                dist = rng.uniform(inner + r, outer - r)
                ang = rng.uniform(0.0, 2 * np.pi)
                cx, cz = dist * np.cos(ang), dist * np.sin(ang)
                if all(np.hypot(cx - x, cz - z) > r + rr + 0.12 for x, z, rr in circles):
                    break
            else:  # pragma: no cover - the annulus always has room for five boxes this small
                raise RuntimeError("could not place the sample boxes")
            hy = rng.uniform(0.6, 0.85) if tall else rng.uniform(0.12, 0.5)
            yaw = 0.0 if i in (0, 4) else float(rng.choice([-1.0, 1.0]) * rng.uniform(12.0, 45.0))
            palette = rng.uniform(0.08, 0.95, size=(3, 3))
            boxes.append((cx, cz, hx, hy, hz, yaw, (kinds[i], palette.tolist(), sizes[i])))
            circles.append((cx, cz, r))
        # The stacked box's bounding circle fits inside its support's footprint, whatever its yaw.
        base = int(np.argmax([min(b[2], b[4]) for b in boxes]))
        cx, cz, bhx, _, bhz = boxes[base][:5]
        room = min(bhx, bhz)
        h = rng.uniform(0.45, 0.65) * room / np.sqrt(2.0)
        slack = room - h * np.sqrt(2.0)
        off = rng.uniform(-slack, slack, size=2) / np.sqrt(2.0)
        palette = rng.uniform(0.08, 0.95, size=(3, 3))
        boxes.append(
            (cx + off[0], cz + off[1], h, rng.uniform(0.1, 0.3), h, float(rng.uniform(-45, 45)),
             ("dots", palette.tolist(), 0.11))
        )
        return boxes, {5: base}

    def _make_materials(self, boxes, rng) -> list[_Material]:
        # Other seeds keep the room's look (wood, brick, plaster) but shift its hues a little.
        hue = 0.0 if rng is None else float(rng.uniform(-0.5, 0.5))
        mats: list[_Material] = []
        for face, (kind, palette, size) in enumerate(_ROOM_MATERIALS):
            pal = np.asarray(palette, np.float64)
            if rng is not None:
                pal = _hue_rotate(pal, hue + rng.uniform(-0.25, 0.25))
            mats.append(
                _Material(kind, pal.astype(np.float32), _key(self.seed, 0, face), size,
                          windows=list(_ROOM_WINDOWS.get(face, [])))
            )
        for b, (*_, (kind, palette, size)) in enumerate(boxes):
            pal = np.asarray(palette, np.float64)
            for face in range(6):
                # Each face of a box gets its own tint, so faces are told apart by colour too.
                tint = _hue_rotate(pal, 0.12 * (face - 2.5)) * (0.94 + 0.025 * face)
                mats.append(_Material(kind, np.clip(tint, 0, 1).astype(np.float32),
                                      _key(self.seed, b + 1, face), size))
        return mats

    # -- geometry ----------------------------------------------------------------------------------

    @property
    def bounds(self) -> np.ndarray:
        """``[2, 3]`` float32: the room's min and max corners (x, y, z) in world metres."""
        return np.stack([-ROOM_HALF, ROOM_HALF]).astype(np.float32)

    @property
    def num_boxes(self) -> int:
        return len(self._centre) - 1

    def _intersect(self, origin: np.ndarray, dirs: tuple, candidates: list | None = None,
                   want_cos: bool = False):
        """Nearest positive hit of rays ``origin + t dirs`` with every body's surface (float64).

        Slab method per body in its local frame, in two passes: the nearest ``t`` and body of
        every ray first, then the face and local hit point of each body's winning rays only.

        Args:
            origin: ``[3]`` world ray origin.
            dirs: three ``[P]`` arrays, the world x, y, z components of the ray directions.
            candidates: optional, per body, the ray indices that can hit it at all (``None``:
                every ray); it only saves work.
            want_cos: also return ``|cos|`` of the angle between each ray and its face normal.

        Returns:
            ``t [P]`` (inf where nothing is hit), ``surface [P]`` int64 (``6 * body + face``, -1
            for no hit), the hit point in the hit body's frame as three ``[P]`` arrays, and
            ``cos [P]`` (or ``None``).
        """
        P = dirs[0].shape[0]
        t_best = np.full(P, np.inf)
        body_best = np.full(P, -1, np.int64)
        with np.errstate(divide="ignore", invalid="ignore"):
            for body in range(len(self._centre)):
                sel = None if candidates is None else candidates[body]
                if sel is not None and sel.size == 0:
                    continue
                d_loc, o = self._local_rays(body, origin, dirs, sel)
                t = self._slab_t(o, self._half[body], d_loc)
                if sel is None:
                    win = t < t_best
                    t_best = np.where(win, t, t_best)
                    body_best[win] = body
                else:
                    win = t < t_best[sel]
                    dst = sel[win]
                    t_best[dst] = t[win]
                    body_best[dst] = body
        surface = np.full(P, -1, np.int64)
        local = tuple(np.zeros(P) for _ in range(3))
        cos = np.ones(P) if want_cos else None
        for body in range(len(self._centre)):
            # The room wins most rays: evaluate it everywhere instead of gathering its rays.
            sel = None if body == 0 else np.flatnonzero(body_best == body)
            if sel is not None and sel.size == 0:
                continue
            d_loc, o = self._local_rays(body, origin, dirs, sel)
            t = t_best if sel is None else t_best[sel]
            t = np.where(np.isfinite(t), t, 0.0)
            h = self._half[body]
            p = [o[k] + t * d_loc[k] for k in range(3)]
            # The hit coordinate on its face plane is +-h; the other two are within +-h, so the face
            # axis is the one of largest |p_k| / h_k (on an edge either face is right).
            r = [np.abs(p[k]) / h[k] for k in range(3)]
            axis = np.where(r[1] > r[0], 1, 0)
            axis = np.where(r[2] > np.maximum(r[0], r[1]), 2, axis)
            p_axis = np.where(axis == 0, p[0], np.where(axis == 1, p[1], p[2]))
            face = 6 * body + 2 * axis + (p_axis > 0.0)
            if sel is None:
                hit = body_best == body
                surface = np.where(hit, face, surface)
                local = tuple(np.where(hit, p[k], local[k]) for k in range(3))
            else:
                surface[sel] = face
                for k in range(3):
                    local[k][sel] = p[k]
            if want_cos:
                d_axis = np.where(axis == 0, d_loc[0], np.where(axis == 1, d_loc[1], d_loc[2]))
                norm = np.sqrt(d_loc[0] ** 2 + d_loc[1] ** 2 + d_loc[2] ** 2)
                c = np.abs(d_axis) / np.maximum(norm, 1e-300)
                if sel is None:
                    cos = np.where(body_best == body, c, cos)
                else:
                    cos[sel] = c
        return t_best, surface, local, cos

    def _local_rays(self, body: int, origin: np.ndarray, dirs: tuple, sel):
        """Ray directions (three arrays) and origin (``[3]``) in ``body``'s local frame."""
        R = self._rot[body]
        o = (origin - self._centre[body]) @ R
        d = dirs if sel is None else tuple(x[sel] for x in dirs)
        if np.array_equal(R, np.eye(3)):
            return d, o
        return tuple(d[0] * R[0, k] + d[1] * R[1, k] + d[2] * R[2, k] for k in range(3)), o

    @staticmethod
    def _slab_t(o: np.ndarray, h: np.ndarray, d: tuple) -> np.ndarray:
        """Nearest positive ray parameter on a box ``|x_k| <= h_k`` (inf for none); rays start inside
        or outside. Division by an exact zero gives +-inf, which the slab test handles, except
        when the origin lies exactly on a slab plane (0 * inf): those offsets are nudged by 1e-12."""
        lo = hi = None
        for k in range(3):
            inv = 1.0 / d[k]
            c0, c1 = -h[k] - o[k], h[k] - o[k]
            c0 = c0 if c0 != 0.0 else -1e-12
            c1 = c1 if c1 != 0.0 else 1e-12
            a = c0 * inv
            b = c1 * inv
            lo_k, hi_k = np.minimum(a, b), np.maximum(a, b)
            lo = lo_k if lo is None else np.maximum(lo, lo_k)
            hi = hi_k if hi is None else np.minimum(hi, hi_k)
        # Outside a body the ray enters at lo; inside it (the room) it leaves at hi.
        t = np.where(lo > 0.0, lo, hi)
        t[(lo > hi) | (hi <= 0.0)] = np.inf
        return t

    def _candidates(self, T: np.ndarray, Km: np.ndarray, H: int, W: int) -> list:
        """Per body, the flat pixel indices whose rays can hit it (``None``: all of them).

        A box wholly in front of the camera projects inside the convex hull of its projected
        corners, so only pixel centres within their bounding rectangle (plus a pixel) can see it.
        """
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, -1).T
        R, C = T[:3, :3], T[:3, 3]
        out: list = [None]  # the room: every ray
        for body in range(1, len(self._centre)):
            corners = self._centre[body] + (signs * self._half[body]) @ self._rot[body].T
            cam = (corners - C) @ R
            if np.any(cam[:, 2] <= 1e-6):
                out.append(None)
                continue
            u = Km[0, 0] * cam[:, 0] / cam[:, 2] + Km[0, 2]
            v = Km[1, 1] * cam[:, 1] / cam[:, 2] + Km[1, 2]
            u0, u1 = max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 1, W - 1)
            v0, v1 = max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 1, H - 1)
            if u0 > u1 or v0 > v1:
                out.append(np.zeros(0, np.int64))
                continue
            out.append((np.arange(v0, v1 + 1)[:, None] * W + np.arange(u0, u1 + 1)[None, :]).ravel())
        return out

    def surface_distance(self, points: np.ndarray) -> np.ndarray:
        """Unsigned Euclidean distance from world points to the nearest scene surface.

        Args:
            points: ``[N, 3]`` (or any ``[..., 3]``) world points in metres; must be finite.

        Returns:
            ``[N]`` (``[...]``) float32 metres: the distance to the nearest point of any room face
            or box face (the boundary of each box, so points inside a box get the distance to its
            faces). Exact up to float64 rounding (the boundary of an oriented box is measured in
            its local frame).
        """
        p = np.asarray(points, dtype=np.float64)
        if p.ndim < 1 or p.shape[-1] != 3:
            raise ValueError(f"points: expected shape [N, 3], got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise ValueError("points: contains NaN or inf")
        flat = p.reshape(-1, 3)
        local = np.einsum("bpj,bjk->bpk", flat[None, :, :] - self._centre[:, None, :], self._rot)
        q = np.abs(local) - self._half[:, None, :]
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        dist = np.abs(outside + inside).min(axis=0)
        return dist.astype(np.float32).reshape(p.shape[:-1])

    # -- rendering ---------------------------------------------------------------------------------

    def _shade(self, surface: np.ndarray, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Colour (float32 [P, 3] in [0, 1]) and window-glass mask of hit points, grouped by surface."""
        P = surface.shape[0]
        colour = np.zeros((P, 3), np.float32)
        glass = np.zeros(P, bool)
        order = np.argsort(surface, kind="stable")
        ids, starts = np.unique(surface[order], return_index=True)
        ends = np.append(starts[1:], P)
        for sid, a, b in zip(ids, starts, ends):
            if sid < 0:
                continue
            sel = order[a:b]
            body, face = divmod(int(sid), 6)
            ax_s, ax_t = _FACE_ST_AXES[face // 2]
            # Coordinates from the body's corner, so patterns do not depend on where the centre is.
            s = local[ax_s][sel] + self._half[body, ax_s]
            t = local[ax_t][sel] + self._half[body, ax_t]
            mat = self._materials[sid]
            col = _TEXTURES[mat.kind](s, t, mat)
            for w_i, rect in enumerate(mat.windows):
                wcol, weight, wglass = _window_overlay(s, t, rect, mat.key + 101 * (w_i + 1))
                col = _lerp(col, wcol, weight)
                glass[sel] |= wglass
            colour[sel] = col * np.float32(mat.shade)
        return colour, glass

    def render(
        self, camera_pose: np.ndarray, K: np.ndarray, height: int, width: int, *, holes: bool = False
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render one RGB-D frame by exact ray casting.

        Args:
            camera_pose: ``[4, 4]`` camera-to-world pose (``X_world = R X_cam + t``).
            K: ``[3, 3]`` zero-skew intrinsics in pixels.
            height, width: image size (>= 1 each).
            holes: mimic a depth sensor: depth is set invalid (0) on window glass, beyond
                ``MAX_RANGE``, in a one-pixel occlusion shadow on the far side of depth edges, and
                on about half of the pixels (chosen by a fixed pixel hash) whose ray meets the
                surface at a grazing angle. Colour is unchanged.

        Returns:
            ``rgb [H, W, 3]`` uint8 and ``depth [H, W]`` float32 z-depth in metres (0 where a ray
            hits nothing, which only happens for a camera outside the room; such pixels are black).

        Convention:
            Pixel ``(u, v)`` has its centre at ``(u, v)``; its camera ray is
            ``((u - cx) / fx, (v - cy) / fy, 1)``, rotated to the world by the pose's rotation, so
            the ray parameter of the hit is the depth. Computed in float64 from the given float32
            values, then rounded once.
        """
        T = np.asarray(camera_pose, dtype=np.float64)
        Km = np.asarray(K, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"camera_pose: expected shape [4, 4], got {T.shape}")
        if Km.shape != (3, 3):
            raise ValueError(f"K: expected shape [3, 3], got {Km.shape}")
        if not (np.all(np.isfinite(T)) and np.all(np.isfinite(Km))):
            raise ValueError("camera_pose and K must be finite")
        if Km[0, 0] <= 0 or Km[1, 1] <= 0:
            raise ValueError(f"K: focal lengths must be positive, got fx={Km[0, 0]}, fy={Km[1, 1]}")
        for name, n in (("height", height), ("width", width)):
            if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
                raise ValueError(f"{name} must be a positive integer, got {n!r}")
        H, W = int(height), int(width)
        fx, fy, cx, cy = Km[0, 0], Km[1, 1], Km[0, 2], Km[1, 2]
        x = (np.arange(W, dtype=np.float64) - cx) / fx
        y = (np.arange(H, dtype=np.float64) - cy) / fy
        R, origin = T[:3, :3], T[:3, 3]
        # World ray directions R @ (x, y, 1), one [P] array per component (no [P, 3] temporaries).
        dirs = tuple(
            (R[k, 0] * x[None, :] + (R[k, 1] * y + R[k, 2])[:, None]).ravel() for k in range(3)
        )
        t, surface, local, cos = self._intersect(
            origin, dirs, self._candidates(T, Km, H, W), want_cos=holes
        )
        hit = surface >= 0
        colour, glass = self._shade(surface, local)
        rgb = np.clip(colour * 255.0 + 0.5, 0, 255).astype(np.uint8).reshape(H, W, 3)
        rgb[~hit.reshape(H, W)] = 0
        depth = np.where(hit, t, 0.0).reshape(H, W)
        if holes:
            depth = self._sensor_holes(depth, glass.reshape(H, W), cos.reshape(H, W))
        return rgb, depth.astype(np.float32)

    def _sensor_holes(self, depth: np.ndarray, glass: np.ndarray, cos: np.ndarray) -> np.ndarray:
        H, W = depth.shape
        drop = glass | (depth > MAX_RANGE)
        v, u = np.mgrid[0:H, 0:W]
        speckle = _hash01(u, v, _key(self.seed, 0xC0FFEE)) < 0.5
        drop |= (cos < GRAZING_COS) & speckle
        # Occlusion shadow: the far side of a depth edge (a structured-light projector's blind spot).
        pad = np.pad(np.where(depth > 0, depth, np.inf), 1, mode="edge")
        nearest = np.minimum.reduce(
            [pad[:-2, 1:-1], pad[2:, 1:-1], pad[1:-1, :-2], pad[1:-1, 2:]]
        )
        drop |= (depth > 0) & (depth > SHADOW_RATIO * nearest)
        return np.where(drop, 0.0, depth)


# --------------------------------------------------------------------------------------------------
# Cameras
# --------------------------------------------------------------------------------------------------


def intrinsics(height: int, width: int, fov_deg: float = 60.0) -> np.ndarray:
    """Pinhole intrinsics with a horizontal field of view ``fov_deg`` and square pixels.

    Returns:
        ``[3, 3]`` float32 with ``fx = fy = width / (2 tan(fov / 2))``, ``cx = (width - 1) / 2``,
        ``cy = (height - 1) / 2`` (the image centre under the pixel-centre convention).
    """
    for name, n in (("height", height), ("width", width)):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise ValueError(f"{name} must be a positive integer, got {n!r}")
    if not (0.0 < float(fov_deg) < 180.0):
        raise ValueError(f"fov_deg must lie in (0, 180), got {fov_deg}")
    f = width / (2.0 * np.tan(np.radians(fov_deg) / 2.0))
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
                    dtype=np.float32)


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Camera-to-world poses ``[N, 4, 4]`` (float64) at ``eye [N, 3]`` looking at ``target [N, 3]``
    with no roll (camera x horizontal, camera y pointing down as far as the view direction allows)."""
    fwd = target - eye
    fwd = fwd / np.linalg.norm(fwd, axis=-1, keepdims=True)
    down = np.array([0.0, 1.0, 0.0])
    right = np.cross(down, fwd)
    right = right / np.linalg.norm(right, axis=-1, keepdims=True)
    cam_down = np.cross(fwd, right)
    T = np.zeros(eye.shape[:-1] + (4, 4))
    T[..., :3, 0] = right
    T[..., :3, 1] = cam_down
    T[..., :3, 2] = fwd
    T[..., :3, 3] = eye
    T[..., 3, 3] = 1.0
    return T


def _heading(yaw: np.ndarray, pitch_down: float) -> np.ndarray:
    """Unit view directions with compass angle ``yaw`` (0 = +z, positive towards +x) tilted down."""
    c = np.cos(pitch_down)
    return np.stack([np.sin(yaw) * c, np.full_like(yaw, np.sin(pitch_down)), np.cos(yaw) * c], -1)


def _yaw_rotate(p: np.ndarray, angle: float) -> np.ndarray:
    """Rotate world points or directions ``[N, 3]`` about the vertical axis through the origin."""
    return p @ _yaw_matrix(angle).T


TRAJECTORY_KINDS = ("orbit", "loop", "line", "cut")


def trajectory(num_frames: int, kind: str = "orbit", *, seed: int = 0) -> np.ndarray:
    """Camera-to-world poses inside the sample room, looking at its content.

    Args:
        num_frames: number of poses (>= 1).
        kind: ``"orbit"``: an arc at 2.4 m from the room centre, looking at a point above the
            floor's centre, 10 degrees a step (the arc spans at most 120 degrees: longer
            trajectories take finer steps), so consecutive frames overlap strongly. ``"loop"``: a
            closed walk on a circle of 2.35 m, looking ahead and 55 degrees inwards; the last pose stops one
            step (at most 15 degrees) before the first, so first and last overlap. ``"line"``: a
            lateral dolly parallel to a wall, 0.55 m from it, 0.25 m a step (at most 3 m in all),
            constant orientation looking across the room. ``"cut"``: the first ``ceil(N / 2)``
            frames stand 5 cm in front of the room centre and look at one wall, the others 5 cm
            behind it look at the opposite wall (each group dollies sideways by up to 0.5 m); both
            groups pitch down 15 degrees and never yaw, so for any
            intrinsics with a vertical half field of view below 75 degrees every point seen by the
            first group lies on one side of a plane and every point seen by the second on the other.
        seed: ``0`` gives the canonical trajectory; other seeds rotate it about the room's
            vertical axis (multiples of 90 degrees for ``"line"`` and ``"cut"``, so they stay
            parallel to the walls) and jitter radius and height slightly.

    Returns:
        ``[N, 4, 4]`` float32 rigid camera-to-world poses (OpenCV camera axes, no roll).

    Convention:
        World y points down; the cameras stay clear of the boxes of any :class:`SampleScene`
        (outside the box annulus, or inside its inner disc for ``"cut"``).
    """
    if isinstance(num_frames, bool) or not isinstance(num_frames, (int, np.integer)) or num_frames < 1:
        raise ValueError(f"num_frames must be a positive integer, got {num_frames!r}")
    if kind not in TRAJECTORY_KINDS:
        raise ValueError(f"kind must be one of {TRAJECTORY_KINDS}, got {kind!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    N = int(num_frames)
    rng = np.random.default_rng(int(seed)) if seed else None
    i = np.arange(N, dtype=np.float64)
    frac = i / (N - 1) if N > 1 else np.zeros(1)

    if kind == "orbit":
        span = np.radians(min(10.0 * (N - 1), 120.0))
        radius, height, start = 2.4, -0.05, 0.0
        if rng is not None:
            radius, height, start = rng.uniform(2.25, 2.6), rng.uniform(-0.2, 0.1), rng.uniform(0, 2 * np.pi)
        phi = start + (frac - 0.5) * span
        eye = np.stack([radius * np.sin(phi), height + 0.08 * np.sin(3 * phi), -radius * np.cos(phi)], -1)
        target = np.broadcast_to(np.array([0.0, 0.75, 0.0]), eye.shape)
        T = _look_at(eye, target)
    elif kind == "loop":
        radius, height, start = 2.35, 0.0, 0.0
        if rng is not None:
            radius, height, start = rng.uniform(2.25, 2.5), rng.uniform(-0.15, 0.1), rng.uniform(0, 2 * np.pi)
        gap = min(2 * np.pi / N, np.radians(15.0))
        theta = start + frac * (2 * np.pi - gap) if N > 1 else np.full(1, start)
        eye = np.stack([radius * np.sin(theta), height + 0.06 * np.sin(2 * theta), -radius * np.cos(theta)], -1)
        # Walking direction (increasing theta: compass angle pi/2 - theta) turned 55 degrees towards
        # the centre (compass angle -theta).
        yaw = np.pi / 2 - theta - np.radians(55.0)
        T = _look_at(eye, eye + _heading(yaw, np.radians(14.0)))
    elif kind == "line":
        quarter = 0 if rng is None else int(rng.integers(4))
        span = min(0.25 * (N - 1), 3.0)
        height = 0.0 if rng is None else rng.uniform(-0.15, 0.15)
        eye = np.stack([(frac - 0.5) * span, np.full(N, height), np.full(N, -2.45)], -1)
        T = _look_at(eye, eye + _heading(np.zeros(N), np.radians(12.0)))
        T = _rotate_poses(T, quarter * np.pi / 2)
    else:  # cut
        quarter = 0 if rng is None else int(rng.integers(4))
        n_a = (N + 1) // 2
        group_b = i >= n_a
        k = np.where(group_b, i - n_a, i)
        n_group = np.where(group_b, N - n_a, n_a)
        lateral = np.where(n_group > 1, k / np.maximum(n_group - 1, 1) - 0.5, 0.0) * min(0.1 * (N - 1), 0.5)
        height = 0.25 if rng is None else rng.uniform(0.15, 0.35)
        # Groups stand 5 cm either side of the plane z = 0 and face away from it.
        eye = np.stack([np.where(group_b, -lateral, lateral), np.full(N, height), np.where(group_b, -0.05, 0.05)], -1)
        yaw = np.where(group_b, np.pi, 0.0)
        T = _look_at(eye, eye + _heading(yaw, np.radians(15.0)))
        T = _rotate_poses(T, quarter * np.pi / 2)
    return _to_float32_rigid(T)


def _rotate_poses(T: np.ndarray, angle: float) -> np.ndarray:
    """Apply a rotation about the world's vertical axis to camera-to-world poses."""
    G = np.eye(4)
    G[:3, :3] = _yaw_matrix(angle)
    return G @ T


def _to_float32_rigid(T: np.ndarray) -> np.ndarray:
    """Re-orthonormalise in float64 (exact SO(3) by SVD) and round once to float32."""
    U, _, Vt = np.linalg.svd(T[:, :3, :3])
    out = T.copy()
    out[:, :3, :3] = U @ Vt
    out[:, 3] = [0.0, 0.0, 0.0, 1.0]
    return out.astype(np.float32)


# --------------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------------


def sample_arrays(
    num_frames: int = 5,
    height: int = 480,
    width: int = 640,
    *,
    kind: str = "orbit",
    seed: int = 0,
    holes: bool = False,
) -> dict[str, np.ndarray]:
    """Render ``num_frames`` frames of ``SampleScene(seed)`` along ``trajectory(num_frames, kind, seed=seed)``.

    Returns:
        dict with ``rgb [N, H, W, 3]`` uint8, ``depth [N, H, W]`` float32 metres (0 = invalid),
        ``K [N, 3, 3]`` float32 (``intrinsics(height, width)``, 60 degree horizontal field of
        view) and ``camera_pose [N, 4, 4]`` float32 camera-to-world.
    """
    scene = SampleScene(seed)
    poses = trajectory(num_frames, kind, seed=seed)
    K = intrinsics(height, width)
    rgb = np.empty((len(poses), height, width, 3), np.uint8)
    depth = np.empty((len(poses), height, width), np.float32)
    for n, pose in enumerate(poses):
        rgb[n], depth[n] = scene.render(pose, K, height, width, holes=holes)
    return {
        "rgb": rgb,
        "depth": depth,
        "K": np.broadcast_to(K, (len(poses), 3, 3)).copy(),
        "camera_pose": poses,
    }


def sample_frames(
    num_frames: int = 5,
    height: int = 480,
    width: int = 640,
    *,
    kind: str = "orbit",
    seed: int = 0,
    holes: bool = False,
) -> list:
    """The frames of :func:`sample_arrays` as ``puzzles_warp.types.Frame`` objects (posed)."""
    from .types import Frame

    arrays = sample_arrays(num_frames, height, width, kind=kind, seed=seed, holes=holes)
    return [
        Frame(rgb=arrays["rgb"][n], depth=arrays["depth"][n], K=arrays["K"][n],
              camera_pose=arrays["camera_pose"][n])
        for n in range(num_frames)
    ]
