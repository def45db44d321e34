"""Surface resolution of splatted views, masking and per-view counts.

After :func:`puzzles_warp.kernels.splat` has chosen a winning point per pixel, these kernels turn
that choice into the view's depth: the depth where the pixel-centre ray meets the winning point's
tangent plane (so that the unprojected pixel lies on the surface the source saw, not half a pixel
beside it), and the frame each pixel's point came from.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import warp as wp

from ._common import any_warp, call_device, check_shape, to_output, to_warp


@wp.func
def _ray_triangle(d: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """Moller-Trumbore for a ray from the origin along ``d``: (t, beta, gamma); t < 0 when missed.

    Barycentric weights are (1 - beta - gamma, beta, gamma) for (a, b, c); a small tolerance on the
    edges makes a ray through the shared edge of two triangles hit at least one of them.
    """
    e1 = b - a
    e2 = c - a
    h = wp.cross(d, e2)
    det = wp.dot(e1, h)
    if wp.abs(det) < 1.0e-12:
        return wp.vec3(-1.0, 0.0, 0.0)
    inv = 1.0 / det
    s = -a
    beta = inv * wp.dot(s, h)
    q = wp.cross(s, e1)
    gamma = inv * wp.dot(d, q)
    t = inv * wp.dot(e2, q)
    eps = 1.0e-4
    if beta < -eps or gamma < -eps or beta + gamma > 1.0 + eps or not (t > 0.0):
        return wp.vec3(-1.0, 0.0, 0.0)
    return wp.vec3(t, beta, gamma)


@wp.func
def _surface_vertex(src_depth: wp.array3d(dtype=float), f: int, x: int, y: int) -> float:
    d = src_depth[f, y, x]
    if d > 0.0 and wp.isfinite(d):
        return d
    return 0.0


@wp.struct
class _Hit:
    t: float
    beta: float
    gamma: float
    x0: int
    y0: int
    tri: int
    f: int


@wp.func
def _search(
    j: int,
    ray: wp.vec3,
    c: wp.vec3,
    R: wp.mat33,
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    point_frame: wp.array(dtype=wp.int32),
    point_pixel: wp.array(dtype=wp.int32),
    src_pts: wp.array3d(dtype=wp.vec3),
    src_depth: wp.array3d(dtype=float),
    src_K: wp.array(dtype=wp.mat33),
    src_pose: wp.array(dtype=wp.mat44),
    edge_rel: float,
    min_cos: float,
) -> _Hit:
    """Nearest hit of the ray (origin c, direction ray) on the source surface around point j."""
    hit = _Hit()
    hit.t = -1.0
    f = point_frame[j]
    hit.f = f
    Hs = src_depth.shape[1]
    Ws = src_depth.shape[2]
    qpix = point_pixel[j]
    qx = qpix % Ws
    qy = qpix // Ws
    p = points[j]
    # Initial guess of where the ray meets the surface: the point's tangent plane, else its depth.
    z_p = wp.dot(wp.vec3(R[0, 2], R[1, 2], R[2, 2]), p - c)
    t0 = z_p
    n = normals[j]
    denom = wp.dot(n, ray)
    if wp.length_sq(n) > 0.5 and wp.abs(denom) > 1.0e-3 * wp.length(ray):
        tp = wp.dot(n, p - c) / denom
        if tp > 0.0 and wp.abs(tp - z_p) <= 0.25 * z_p:
            t0 = tp
    # Project the guess into the point's frame to find the source cell the ray crosses there.
    Ts = src_pose[f]
    Ks = src_K[f]
    Rs = wp.mat33(Ts[0, 0], Ts[0, 1], Ts[0, 2], Ts[1, 0], Ts[1, 1], Ts[1, 2], Ts[2, 0], Ts[2, 1], Ts[2, 2])
    cs = wp.vec3(Ts[0, 3], Ts[1, 3], Ts[2, 3])
    Xs = wp.transpose(Rs) * (c + t0 * ray - cs)
    cx0 = qx
    cy0 = qy
    if Xs[2] > 0.0:
        px = Ks[0, 0] * Xs[0] / Xs[2] + Ks[0, 2]
        py = Ks[1, 1] * Xs[1] / Xs[2] + Ks[1, 2]
        if wp.abs(px - float(qx)) < 4.0 and wp.abs(py - float(qy)) < 4.0:
            cx0 = int(wp.floor(px))
            cy0 = int(wp.floor(py))
    # The cell of the guess first; the 3x3 cells around it only when the ray misses it.
    for ring in range(2):
        if ring == 1 and hit.t > 0.0:
            break
        for k in range(9):
            if ring == 0 and k > 0:
                break
            ox = int(0)
            oy = int(0)
            if ring == 1:
                ox = k % 3 - 1
                oy = k // 3 - 1
            x0 = cx0 + ox
            y0 = cy0 + oy
            if x0 < 0 or y0 < 0 or x0 + 1 >= Ws or y0 + 1 >= Hs:
                continue
            d10 = _surface_vertex(src_depth, f, x0 + 1, y0)
            d01 = _surface_vertex(src_depth, f, x0, y0 + 1)
            P10 = src_pts[f, y0, x0 + 1] - c
            P01 = src_pts[f, y0 + 1, x0] - c
            for tri in range(2):
                # Cell split along the 10-01 diagonal: (00, 10, 01) and (11, 10, 01).
                da = _surface_vertex(src_depth, f, x0 + tri, y0 + tri)
                lo = wp.min(da, wp.min(d10, d01))
                hi = wp.max(da, wp.max(d10, d01))
                # Three valid vertices on one surface: a depth spread beyond edge_rel is a
                # discontinuity (the cell straddles an occlusion edge), not a surface.
                if lo <= 0.0 or hi > lo * (1.0 + edge_rel):
                    continue
                A = src_pts[f, y0 + tri, x0 + tri] - c
                # A triangle seen edge-on from its own camera is a skin across an occlusion edge
                # (foreground and background a few per cent apart in depth), not a surface.
                nt = wp.cross(P10 - A, P01 - A)
                view_dir = (A + P10 + P01) / 3.0 - (cs - c)
                if wp.abs(wp.dot(nt, view_dir)) < min_cos * wp.length(nt) * wp.length(view_dir):
                    continue
                h = _ray_triangle(ray, A, P10, P01)
                if h[0] > 0.0 and (hit.t < 0.0 or h[0] < hit.t):
                    hit.t = h[0]
                    hit.beta = h[1]
                    hit.gamma = h[2]
                    hit.x0 = x0
                    hit.y0 = y0
                    hit.tri = tri
    return hit


@wp.kernel
def _resolve_kernel(
    index: wp.array3d(dtype=wp.int32),
    splat_depth: wp.array3d(dtype=wp.float32),
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    point_frame: wp.array(dtype=wp.int32),
    src_pts: wp.array3d(dtype=wp.vec3),
    src_depth: wp.array3d(dtype=float),
    src_rgb: wp.array3d(dtype=wp.vec3ub),
    src_K: wp.array(dtype=wp.mat33),
    src_pose: wp.array(dtype=wp.mat44),
    K: wp.array(dtype=wp.mat33),
    pose: wp.array(dtype=wp.mat44),
    point_pixel: wp.array(dtype=wp.int32),
    edge_rel: float,
    min_cos: float,
    fill_radius: int,
    background: wp.vec3ub,
    depth: wp.array3d(dtype=wp.float32),
    rgb: wp.array3d(dtype=wp.vec3ub),
    valid: wp.array3d(dtype=wp.bool),
    source: wp.array3d(dtype=wp.int32),
):
    v, y, x = wp.tid()
    H = index.shape[1]
    W = index.shape[2]
    Ws = src_depth.shape[2]
    T = pose[v]
    Kv = K[v]
    R = wp.mat33(T[0, 0], T[0, 1], T[0, 2], T[1, 0], T[1, 1], T[1, 2], T[2, 0], T[2, 1], T[2, 2])
    c = wp.vec3(T[0, 3], T[1, 3], T[2, 3])
    ray = R * wp.vec3((float(x) - Kv[0, 2]) / Kv[0, 0], (float(y) - Kv[1, 2]) / Kv[1, 1], 1.0)
    i = index[v, y, x]
    best = _Hit()
    best.t = -1.0
    # A covered pixel whose point lies well behind its neighbours' points is a bleed-through: a
    # far point seen through a gap between the splats of a nearer, magnified surface.
    suspect = i < 0
    if i >= 0:
        best = _search(i, ray, c, R, points, normals, point_frame, point_pixel, src_pts, src_depth, src_K, src_pose, edge_rel, min_cos)
        z_own = splat_depth[v, y, x]
        for dy in range(-1, 2):
            for dx in range(-1, 2):
                yy = wp.clamp(y + dy, 0, H - 1)
                xx = wp.clamp(x + dx, 0, W - 1)
                zn = splat_depth[v, yy, xx]
                if zn > 0.0 and z_own > zn * (1.0 + edge_rel):
                    suspect = True
        if best.t < 0.0:
            suspect = True
    # Empty, bleed-through and unresolved pixels try the surfaces around the winners of their
    # neighbours, nearest ring first, and keep the nearest hit: gaps between splats on a magnified
    # surface close, while a disocclusion stays open (no source triangle spans it).
    if suspect:
        last = i
        for r in range(1, fill_radius + 1):
            if best.t > 0.0 and r > 1:
                break
            for dy in range(-r, r + 1):
                for dx in range(-r, r + 1):
                    if wp.max(wp.abs(dx), wp.abs(dy)) != r:
                        continue
                    yy = y + dy
                    xx = x + dx
                    if yy < 0 or yy >= H or xx < 0 or xx >= W:
                        continue
                    j = index[v, yy, xx]
                    if j < 0 or j == last or j == i:
                        continue
                    last = j
                    h = _search(j, ray, c, R, points, normals, point_frame, point_pixel, src_pts, src_depth, src_K, src_pose, edge_rel, min_cos)
                    if h.t > 0.0 and (best.t < 0.0 or h.t < best.t):
                        best = h
    if best.t > 0.0:
        f = best.f
        xa = best.x0 + best.tri
        ya = best.y0 + best.tri
        ca = src_rgb[f, ya, xa]
        cb = src_rgb[f, best.y0, best.x0 + 1]
        cc = src_rgb[f, best.y0 + 1, best.x0]
        wa = 1.0 - best.beta - best.gamma
        col = wp.vec3ub(wp.uint8(0), wp.uint8(0), wp.uint8(0))
        for ch in range(3):
            val = wa * float(ca[ch]) + best.beta * float(cb[ch]) + best.gamma * float(cc[ch])
            col[ch] = wp.uint8(int(wp.clamp(wp.floor(val + 0.5), 0.0, 255.0)))
        rgb[v, y, x] = col
        depth[v, y, x] = best.t
        valid[v, y, x] = True
        source[v, y, x] = f
    elif i >= 0:
        # Something is there but its depth is uncertain (an occlusion edge): colour, no depth.
        f = point_frame[i]
        q = point_pixel[i]
        rgb[v, y, x] = src_rgb[f, q // Ws, q % Ws]
        depth[v, y, x] = 0.0
        valid[v, y, x] = False
        source[v, y, x] = f
    else:
        rgb[v, y, x] = background
        depth[v, y, x] = 0.0
        valid[v, y, x] = False
        source[v, y, x] = -1


@wp.kernel
def _mask_kernel(
    agree: wp.array3d(dtype=wp.bool),
    depth: wp.array3d(dtype=wp.float32),
    valid: wp.array3d(dtype=wp.bool),
):
    v, y, x = wp.tid()
    if valid[v, y, x] and not agree[v, y, x]:
        depth[v, y, x] = 0.0
        valid[v, y, x] = False


@wp.kernel
def _count_rows_kernel(mask: wp.array3d(dtype=wp.bool), counts: wp.array(dtype=wp.int32)):
    v, y = wp.tid()
    n = int(0)
    for x in range(mask.shape[2]):
        if mask[v, y, x]:
            n += 1
    if n > 0:
        wp.atomic_add(counts, v, n)


@wp.kernel
def _count_index_rows_kernel(index: wp.array3d(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    v, y = wp.tid()
    n = int(0)
    for x in range(index.shape[2]):
        if index[v, y, x] >= 0:
            n += 1
    if n > 0:
        wp.atomic_add(counts, v, n)


def resolve_surface(
    index: Any,
    splat_depth: Any,
    points: Any,
    normals: Any,
    point_frame: Any,
    point_pixel: Any,
    src_pts: Any,
    src_depth: Any,
    src_rgb: Any,
    src_K: Any,
    src_pose: Any,
    K: Any,
    camera_pose: Any,
    *,
    edge_rel: float = 0.05,
    min_cos: float = 0.1,
    fill_radius: int = 2,
    background: Sequence[int] = (255, 255, 255),
    device: Any = None,
) -> tuple[Any, Any, Any, Any]:
    """Depth and colour of splatted pixels on the source surface their winning points came from.

    The splat decides visibility (which point is nearest along each pixel); this pass pins the
    pixel on the source's surface: the pixel-centre ray is intersected with the triangles of the
    winner's source frame (each 2x2 cell of source pixels split into two triangles of their world
    points, cells straddling a depth edge skipped), starting at the cell where the ray meets the
    winner's tangent plane and widening to the 3x3 cells around it. The hit gives the depth and the
    barycentric colour. Since a point of such a triangle projects into the source inside the cell
    with a depth between its corners' depths, every resolved pixel agrees with its source in the
    sense of :func:`agreement` (neighbourhood mode) by construction.

    Convention:
        Pixel centres at integer ``(u, v)``; poses camera-to-world; depth is z in the view camera.

    Args:
        index: ``[V, H, W]`` int32 winning point per pixel (-1 = empty), from ``splat``.
        splat_depth: ``[V, H, W]`` the winners' depths, from ``splat`` (finds bleed-through).
        points: ``[P, 3]`` world points that were splatted; normals: ``[P, 3]`` (zero = unknown).
        point_frame: ``[P]`` int32 frame of each point; point_pixel: ``[P]`` int32 its flat pixel
            index ``row * Ws + col`` in that frame.
        src_pts: ``[F, Hs, Ws, 3]`` world point maps of the frames; src_depth: ``[F, Hs, Ws]``;
            src_rgb: ``[F, Hs, Ws, 3]`` uint8; src_K ``[F, 3, 3]``, src_pose ``[F, 4, 4]``.
        K: ``[V, 3, 3]``; camera_pose: ``[V, 4, 4]`` camera-to-world, of the views.
        edge_rel: largest relative depth spread of a triangle's corners that still counts as one
            surface (sensor noise is ~1 %; occlusion edges are far above 5 %).
        min_cos: smallest |cos| between a triangle's normal and its own camera's viewing ray:
            triangles seen nearly edge-on (beyond ~84 degrees) are skins across occlusion edges
            whose depths happen to lie within ``edge_rel``.
        fill_radius: pixels whose own winner gives no hit (or that no point covered) try the
            winners of neighbours up to this many pixels away, nearest ring first: gaps between
            splats on magnified surfaces close, disocclusions (no source triangle) stay empty.
        background: colour of empty pixels.

    Returns:
        ``(depth [V, H, W] float32, rgb [V, H, W, 3] uint8, valid [V, H, W] bool,
        source [V, H, W] int32)``: depth 0 and valid False where empty or where no surface triangle
        is hit (such pixels keep the winner's colour: something is there, its depth is uncertain);
        source is the frame of the surface hit (or of the winner), -1 where empty.
    """
    arrays = (index, splat_depth, points, normals, point_frame, point_pixel, src_pts, src_depth, src_rgb, src_K, src_pose, K, camera_pose)
    dev = call_device(device, *arrays)
    as_warp = any_warp(*arrays)
    dims: dict[str, int] = {}
    check_shape("index", index, ("V", "H", "W"), dims)
    check_shape("splat_depth", splat_depth, ("V", "H", "W"), dims)
    check_shape("points", points, ("P", 3), dims)
    check_shape("normals", normals, ("P", 3), dims)
    check_shape("point_frame", point_frame, ("P",), dims)
    check_shape("point_pixel", point_pixel, ("P",), dims)
    check_shape("src_pts", src_pts, ("F", "Hs", "Ws", 3), dims)
    check_shape("src_depth", src_depth, ("F", "Hs", "Ws"), dims)
    check_shape("src_rgb", src_rgb, ("F", "Hs", "Ws", 3), dims)
    check_shape("src_K", src_K, ("F", 3, 3), dims)
    check_shape("src_pose", src_pose, ("F", 4, 4), dims)
    check_shape("K", K, ("V", 3, 3), dims)
    check_shape("camera_pose", camera_pose, ("V", 4, 4), dims)
    V, H, W = dims["V"], dims["H"], dims["W"]
    bg = wp.vec3ub(*(int(b) for b in background))
    depth = wp.zeros((V, H, W), dtype=wp.float32, device=dev)
    rgb = wp.zeros((V, H, W), dtype=wp.vec3ub, device=dev)
    valid = wp.zeros((V, H, W), dtype=wp.bool, device=dev)
    source = wp.full((V, H, W), -1, dtype=wp.int32, device=dev)
    if V * H * W > 0:
        wp.launch(
            _resolve_kernel,
            dim=(V, H, W),
            inputs=[
                to_warp(index, wp.int32, dev, "index"),
                to_warp(splat_depth, wp.float32, dev, "splat_depth"),
                to_warp(points, wp.vec3, dev, "points"),
                to_warp(normals, wp.vec3, dev, "normals"),
                to_warp(point_frame, wp.int32, dev, "point_frame"),
                to_warp(src_pts, wp.vec3, dev, "src_pts"),
                to_warp(src_depth, wp.float32, dev, "src_depth"),
                to_warp(src_rgb, wp.vec3ub, dev, "src_rgb"),
                to_warp(src_K, wp.mat33, dev, "src_K"),
                to_warp(src_pose, wp.mat44, dev, "src_pose"),
                to_warp(K, wp.mat33, dev, "K"),
                to_warp(camera_pose, wp.mat44, dev, "camera_pose"),
                to_warp(point_pixel, wp.int32, dev, "point_pixel"),
                float(edge_rel),
                float(min_cos),
                int(fill_radius),
                bg,
            ],
            outputs=[depth, rgb, valid, source],
            device=dev,
        )
    return tuple(to_output(a, as_warp) for a in (depth, rgb, valid, source))


def resolve_surface_reference(
    index, splat_depth, points, normals, point_frame, point_pixel, src_pts, src_depth, src_rgb, src_K, src_pose, K,
    camera_pose, *, edge_rel=0.05, min_cos=0.1, fill_radius=2, background=(255, 255, 255),
):
    """NumPy twin of :func:`resolve_surface` (per-pixel Python loops: small test images only)."""
    index = np.asarray(index)
    splat_depth = np.asarray(splat_depth, np.float32)
    V, H, W = index.shape
    points = np.asarray(points, np.float32)
    normals = np.asarray(normals, np.float32)
    src_pts = np.asarray(src_pts, np.float32)
    src_rgb = np.asarray(src_rgb)
    src_depth = np.asarray(src_depth, np.float32)
    F, Hs, Ws = src_depth.shape
    sd = np.where(np.isfinite(src_depth) & (src_depth > 0), src_depth, 0.0).astype(np.float32)
    depth = np.zeros((V, H, W), np.float32)
    rgb = np.zeros((V, H, W, 3), np.uint8)
    valid = np.zeros((V, H, W), bool)
    source = np.full((V, H, W), -1, np.int32)

    def ray_triangle(d, a, b, c):
        e1, e2 = b - a, c - a
        h = np.cross(d, e2)
        det = np.dot(e1, h)
        if abs(det) < 1e-12:
            return None
        inv = 1.0 / det
        s = -a
        beta = inv * np.dot(s, h)
        q = np.cross(s, e1)
        gamma = inv * np.dot(d, q)
        t = inv * np.dot(e2, q)
        if beta < -1e-4 or gamma < -1e-4 or beta + gamma > 1 + 1e-4 or not t > 0:
            return None
        return t, beta, gamma

    def search(j, ray, c, R):
        f = int(point_frame[j])
        qy, qx = divmod(int(point_pixel[j]), Ws)
        p = points[j].astype(np.float64)
        z_p = R[:, 2] @ (p - c)
        t0 = z_p
        n = normals[j].astype(np.float64)
        den = n @ ray
        if n @ n > 0.5 and abs(den) > 1e-3 * np.linalg.norm(ray):
            tp = n @ (p - c) / den
            if tp > 0 and abs(tp - z_p) <= 0.25 * z_p:
                t0 = tp
        Ts = np.asarray(src_pose[f], np.float64)
        Ks = np.asarray(src_K[f], np.float64)
        Xs = Ts[:3, :3].T @ (c + t0 * ray - Ts[:3, 3])
        cx0, cy0 = qx, qy
        if Xs[2] > 0:
            px = Ks[0, 0] * Xs[0] / Xs[2] + Ks[0, 2]
            py = Ks[1, 1] * Xs[1] / Xs[2] + Ks[1, 2]
            if abs(px - qx) < 4 and abs(py - qy) < 4:
                cx0, cy0 = int(np.floor(px)), int(np.floor(py))
        best = None
        for ring in range(2):
            if ring == 1 and best is not None:
                break
            offsets = [(0, 0)] if ring == 0 else [(k % 3 - 1, k // 3 - 1) for k in range(9)]
            for ox, oy in offsets:
                x0, y0 = cx0 + ox, cy0 + oy
                if x0 < 0 or y0 < 0 or x0 + 1 >= Ws or y0 + 1 >= Hs:
                    continue
                for tri in range(2):
                    ds = [sd[f, y0 + tri, x0 + tri], sd[f, y0, x0 + 1], sd[f, y0 + 1, x0]]
                    if min(ds) <= 0 or max(ds) > min(ds) * (1 + edge_rel):
                        continue
                    verts = [src_pts[f, y0 + tri, x0 + tri].astype(np.float64) - c, src_pts[f, y0, x0 + 1].astype(np.float64) - c,
                             src_pts[f, y0 + 1, x0].astype(np.float64) - c]
                    nt = np.cross(verts[1] - verts[0], verts[2] - verts[0])
                    view_dir = sum(verts) / 3.0 - (Ts[:3, 3] - c)
                    if abs(nt @ view_dir) < min_cos * np.linalg.norm(nt) * np.linalg.norm(view_dir):
                        continue
                    h = ray_triangle(ray, *verts)
                    if h is not None and (best is None or h[0] < best[0]):
                        best = (h[0], h[1], h[2], x0, y0, tri, f)
        return best

    for v in range(V):
        T = np.asarray(camera_pose[v], np.float64)
        Kv = np.asarray(K[v], np.float64)
        R, c = T[:3, :3], T[:3, 3]
        for y in range(H):
            for x in range(W):
                ray = R @ np.array([(x - Kv[0, 2]) / Kv[0, 0], (y - Kv[1, 2]) / Kv[1, 1], 1.0])
                i = int(index[v, y, x])
                best = None
                suspect = i < 0
                if i >= 0:
                    best = search(i, ray, c, R)
                    z_own = splat_depth[v, y, x]
                    for dy in (-1, 0, 1):
                        for dx in (-1, 0, 1):
                            zn = splat_depth[v, min(max(y + dy, 0), H - 1), min(max(x + dx, 0), W - 1)]
                            if zn > 0 and z_own > zn * (1 + edge_rel):
                                suspect = True
                    suspect = suspect or best is None
                if suspect:
                    last = i
                    for r in range(1, fill_radius + 1):
                        if best is not None and r > 1:
                            break
                        for dy in range(-r, r + 1):
                            for dx in range(-r, r + 1):
                                if max(abs(dx), abs(dy)) != r:
                                    continue
                                yy, xx = y + dy, x + dx
                                if not (0 <= yy < H and 0 <= xx < W):
                                    continue
                                j = int(index[v, yy, xx])
                                if j < 0 or j == last or j == i:
                                    continue
                                last = j
                                h = search(j, ray, c, R)
                                if h is not None and (best is None or h[0] < best[0]):
                                    best = h
                if best is not None:
                    t, b_, g_, x0, y0, tri, f = best
                    w = np.array([1 - b_ - g_, b_, g_])
                    cols = np.stack([src_rgb[f, y0 + tri, x0 + tri], src_rgb[f, y0, x0 + 1], src_rgb[f, y0 + 1, x0]]).astype(np.float64)
                    rgb[v, y, x] = np.clip(np.floor(w @ cols + 0.5), 0, 255).astype(np.uint8)
                    depth[v, y, x] = t
                    valid[v, y, x] = True
                    source[v, y, x] = f
                elif i >= 0:
                    f = int(point_frame[i])
                    qy, qx = divmod(int(point_pixel[i]), Ws)
                    rgb[v, y, x] = src_rgb[f, qy, qx]
                    source[v, y, x] = f
                else:
                    rgb[v, y, x] = np.asarray(background, np.uint8)
    return depth, rgb, valid, source


def mask_disagreeing(agree: Any, depth: Any, valid: Any, *, device: Any = None) -> None:
    """In place: set depth 0 and valid False where a valid pixel does not agree with its source."""
    dev = call_device(device, agree, depth, valid)
    dims: dict[str, int] = {}
    for name, a in (("agree", agree), ("depth", depth), ("valid", valid)):
        check_shape(name, a, ("V", "H", "W"), dims)
    if not (isinstance(depth, wp.array) and isinstance(valid, wp.array)):
        d = np.asarray(depth)
        m = np.asarray(valid) & ~np.asarray(agree, dtype=bool)
        d[m] = 0
        np.asarray(valid)[m] = False
        return
    if depth.size:
        wp.launch(_mask_kernel, dim=depth.shape, inputs=[to_warp(agree, wp.bool, dev, "agree"), depth, valid], device=dev)


def count_per_view(mask: Any, *, device: Any = None) -> Any:
    """Pixels per view of ``[V, H, W]`` that are True (bool mask) or >= 0 (int32 index or source
    map, where -1 means empty): ``[V]`` int32."""
    dev = call_device(device, mask)
    as_warp = any_warp(mask)
    dims: dict[str, int] = {}
    check_shape("mask", mask, ("V", "H", "W"), dims)
    is_index = (mask.dtype == wp.int32) if isinstance(mask, wp.array) else np.issubdtype(np.asarray(mask).dtype, np.integer)
    counts = wp.zeros(dims["V"], dtype=wp.int32, device=dev)
    if dims["V"] * dims["H"] > 0:
        if is_index:
            w = to_warp(mask, wp.int32, dev, "mask")
            wp.launch(_count_index_rows_kernel, dim=(dims["V"], dims["H"]), inputs=[w, counts], device=dev)
        else:
            w = to_warp(mask, wp.bool, dev, "mask")
            wp.launch(_count_rows_kernel, dim=(dims["V"], dims["H"]), inputs=[w, counts], device=dev)
    return to_output(counts, as_warp)
