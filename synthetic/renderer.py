"""Camera rendering: ray / primitive intersection (boxes, cylinders, spheres, ground plane),
nearest-hit casting with pixel-box culling, surface normals and face coordinates, Lambertian
shading under a fixed sun and sky gradient, ``View`` / ``render_view``, and exact visible-surface
depth queries at sub-pixel positions (``surface_depth``)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import _NEAR_Z, _dot3, _rot_y, _rotate
from .materials import _MATERIALS, _Surface, _ground_albedo
from .noise import _mix
from .road import Road
from .scene import _BOX, _CYLINDER, _SPHERE, Prims

_SUN_DIR = np.array([-0.45, -0.75, 0.5]) / np.linalg.norm([-0.45, -0.75, 0.5])  # towards the sun, world
_AMBIENT = 0.42
_SKY_FILL = 0.12
_SUN_GAIN = 0.62
_SKY_HORIZON = np.array([0.78, 0.84, 0.90])
_SKY_ZENITH = np.array([0.33, 0.53, 0.85])

_HIT_SKY, _HIT_GROUND = -1, -2



@dataclass
class _Frames:
    """Per-primitive data for one ray origin: cos / sin of the yaw (n) and the origin in each
    object frame (n x 3 metres)."""
    cos: np.ndarray
    sin: np.ndarray
    origin_local: np.ndarray


def _object_frames(prims: Prims, origin: np.ndarray) -> _Frames:
    c, s = np.cos(prims.yaw), np.sin(prims.yaw)
    rel = origin - prims.centre
    return _Frames(c, s, np.stack([c * rel[:, 0] - s * rel[:, 2], rel[:, 1], s * rel[:, 0] + c * rel[:, 2]], 1))


def _hit_boxes(d: np.ndarray, j: np.ndarray, prims: Prims, fr: _Frames) -> np.ndarray:
    """Ray i (direction d[i], any length) against box j[i]: slab test in the box frame. n t values
    (units of |d|, inf = miss)."""
    c, s, o, half = fr.cos[j], fr.sin[j], fr.origin_local[j], prims.half[j]
    dx, dz = d[:, 0], d[:, 2]
    t_near = t_far = None
    for d_l, o_l, h in ((c * dx - s * dz, o[:, 0], half[:, 0]), (d[:, 1], o[:, 1], half[:, 1]),
                        (s * dx + c * dz, o[:, 2], half[:, 2])):
        inv = 1.0 / d_l
        t1, t2 = (-h - o_l) * inv, (h - o_l) * inv
        lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
        t_near = lo if t_near is None else np.maximum(t_near, lo)
        t_far = hi if t_far is None else np.minimum(t_far, hi)
    return np.where((t_near <= t_far) & (t_near > 1e-6), t_near, np.inf)


def _hit_cylinders(origin: np.ndarray, d: np.ndarray, j: np.ndarray, prims: Prims) -> np.ndarray:
    """Rays against the sides of vertical cylinders j (caps are hidden under crowns / in the ground)."""
    centre, radius, half_h = prims.centre[j], prims.half[j, 0], prims.half[j, 1]
    ox, oz = origin[0] - centre[:, 0], origin[2] - centre[:, 2]
    dx, dz = d[:, 0], d[:, 2]
    a = dx * dx + dz * dz
    bq = ox * dx + oz * dz
    disc = bq * bq - a * (ox * ox + oz * oz - radius * radius)
    t = (-bq - np.sqrt(np.maximum(disc, 0.0))) / np.maximum(a, 1e-12)
    ok = (disc > 0) & (t > 1e-6) & (np.abs(origin[1] + t * d[:, 1] - centre[:, 1]) <= half_h)
    return np.where(ok, t, np.inf)


def _hit_spheres(origin: np.ndarray, d: np.ndarray, j: np.ndarray, prims: Prims) -> np.ndarray:
    """Rays (directions d: n x 3) against spheres j (n): n t values (units of |d|, inf = miss)."""
    rel = origin - prims.centre[j]
    radius = prims.half[j, 0]
    a = d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2
    bq = d[:, 0] * rel[:, 0] + d[:, 1] * rel[:, 1] + d[:, 2] * rel[:, 2]
    disc = bq * bq - a * ((rel * rel).sum(1) - radius * radius)
    t = (-bq - np.sqrt(np.maximum(disc, 0.0))) / a
    return np.where((disc > 0) & (t > 1e-6), t, np.inf)


def _intersect(origin: np.ndarray, d: np.ndarray, j: np.ndarray, prims: Prims, fr: _Frames) -> np.ndarray:
    """Ray i (origin + t d[i], d: n x 3) against primitive j[i]: n t values (inf = miss)."""
    t = np.full(len(j), np.inf)
    kind = prims.kind[j]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for k in (_BOX, _CYLINDER, _SPHERE):
            sel = np.nonzero(kind == k)[0]
            if len(sel) == 0:
                continue
            if k == _BOX:
                t[sel] = _hit_boxes(d[sel], j[sel], prims, fr)
            elif k == _CYLINDER:
                t[sel] = _hit_cylinders(origin, d[sel], j[sel], prims)
            else:
                t[sel] = _hit_spheres(origin, d[sel], j[sel], prims)
    return t


def _cast(origin: np.ndarray, dirs: np.ndarray, prims: Prims, ray: np.ndarray, prim: np.ndarray):
    """Nearest hits of the rays ``origin + t dirs`` (origin: 3 world metres; dirs: n x 3, any length).

    (ray, prim): the candidate pairs left by the caller's culling (m each).
    Returns t (n, in units of |dir|, inf = no hit) and the hit id (n: -1 sky, -2 ground, else the
    primitive index; among exactly equal t the highest index wins, so the result is deterministic).
    """
    down = dirs[:, 1] > 1e-12
    t = np.full(len(dirs), np.inf)
    t[down] = -origin[1] / dirs[down, 1]
    hit = np.where(down, _HIT_GROUND, _HIT_SKY)
    if len(ray) == 0:
        return t, hit
    t_pair = _intersect(origin, dirs[ray], prim, prims, _object_frames(prims, origin))
    closer = np.nonzero(t_pair < t[ray])[0]
    ray, prim, t_pair = ray[closer], prim[closer], t_pair[closer]
    np.minimum.at(t, ray, t_pair)
    win = np.nonzero(t_pair == t[ray])[0]
    best = np.full(len(dirs), -1)
    np.maximum.at(best, ray[win], prim[win])
    return t, np.where(best >= 0, best, hit)


def _expand_rects(r0: np.ndarray, r1: np.ndarray, c0: np.ndarray, c1: np.ndarray):
    """All cells of the integer rectangles rows r0..r1 x cols c0..c1 (inclusive; n each).
    Returns (rectangle index, row, col), one entry per cell."""
    n_rows, n_cols = np.maximum(r1 - r0 + 1, 0), np.maximum(c1 - c0 + 1, 0)
    size = n_rows * n_cols
    rect = np.repeat(np.arange(len(size)), size)
    offset = np.arange(int(size.sum())) - np.repeat(np.cumsum(size) - size, size)
    return rect, r0[rect] + offset // n_cols[rect], c0[rect] + offset % n_cols[rect]


def _to_local(P: np.ndarray, ids: np.ndarray, prims: Prims) -> np.ndarray:
    """Object-frame coordinates (n x 3 metres) of world points P (n x 3) on primitives ids (n)."""
    c, s = np.cos(prims.yaw[ids]), np.sin(prims.yaw[ids])
    rel = P - prims.centre[ids]
    return np.stack([c * rel[:, 0] - s * rel[:, 2], rel[:, 1], s * rel[:, 0] + c * rel[:, 2]], 1)


def _box_face(local: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Face axis (n: 0 x, 1 y, 2 z) of points on box surfaces: the coordinate nearest its bound."""
    return np.argmax(np.abs(local) / half, 1)


def _normals(P: np.ndarray, hit: np.ndarray, prims: Prims) -> np.ndarray:
    """World unit normals (n x 3) at hit points P (n x 3) with ids ``hit`` (no sky)."""
    normal = np.zeros((len(P), 3))
    normal[:, 1] = -1.0
    on_prim = np.nonzero(hit >= 0)[0]
    if len(on_prim) == 0:
        return normal
    ids = hit[on_prim]
    local = _to_local(P[on_prim], ids, prims)
    half = prims.half[ids]
    kind = prims.kind[ids]
    n_l = np.zeros_like(local)
    face = _box_face(local, half)
    rows = np.arange(len(ids))
    n_l[rows, face] = np.sign(local[rows, face])
    cyl = kind == _CYLINDER
    n_l[cyl] = local[cyl] * [1.0, 0.0, 1.0] / half[cyl, :1]
    sph = kind == _SPHERE
    n_l[sph] = local[sph] / half[sph, :1]
    n_l /= np.linalg.norm(n_l, axis=1, keepdims=True)
    c, s = np.cos(prims.yaw[ids]), np.sin(prims.yaw[ids])
    normal[on_prim] = np.stack([c * n_l[:, 0] + s * n_l[:, 2], n_l[:, 1], -s * n_l[:, 0] + c * n_l[:, 2]], 1)
    return normal


_CORNER_SIGNS = np.array([[(i >> 0) & 1, (i >> 1) & 1, (i >> 2) & 1] for i in range(8)], np.float64) * 2 - 1
_EDGES = np.array([(i, i | bit) for bit in (1, 2, 4) for i in range(8) if not i & bit])


def _pixel_boxes(prims: Prims, T_wc: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel bounding boxes (n x 4: u_min, u_max, v_min, v_max; NaN = not in front of the camera)
    of every primitive's oriented bounding box, clipped to the near plane."""
    n = len(prims)
    if n == 0:
        return np.zeros((0, 4))
    local = _CORNER_SIGNS[None] * prims.half[:, None, :]
    world = np.einsum("nij,nkj->nki", _rot_y(prims.yaw), local) + prims.centre[:, None, :]
    cam = _rotate(world - T_wc[:3, 3], T_wc[:3, :3].T)
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]
    za, zb = a[..., 2] - _NEAR_Z, b[..., 2] - _NEAR_Z
    crosses = za * zb < 0
    frac = np.where(crosses, za / np.where(crosses, za - zb, 1.0), 0.0)
    cut = a + frac[..., None] * (b - a)
    pts = np.concatenate([cam, cut], 1)
    valid = np.concatenate([cam[..., 2] >= _NEAR_Z, crosses], 1)
    z = np.where(valid, pts[..., 2], 1.0)
    u = K[0, 0] * pts[..., 0] / z + K[0, 2]
    v = K[1, 1] * pts[..., 1] / z + K[1, 2]
    out = np.stack([np.where(valid, u, np.inf).min(1), np.where(valid, u, -np.inf).max(1),
                    np.where(valid, v, np.inf).min(1), np.where(valid, v, -np.inf).max(1)], 1)
    out[~valid.any(1)] = np.nan
    return out


def _grid_pairs(boxes: np.ndarray, image_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(row-major pixel index, primitive index) pairs for every pixel centre inside a primitive's
    pixel box."""
    h, w = image_hw
    with np.errstate(invalid="ignore"):
        u0 = np.clip(np.ceil(boxes[:, 0] - 0.5), 0, w)
        u1 = np.clip(np.floor(boxes[:, 1] + 0.5), -1, w - 1)
        v0 = np.clip(np.ceil(boxes[:, 2] - 0.5), 0, h)
        v1 = np.clip(np.floor(boxes[:, 3] + 0.5), -1, h - 1)
        live = np.nonzero((u1 >= u0) & (v1 >= v0))[0]
    rect, rows, cols = _expand_rects(*(a[live].astype(np.int64) for a in (v0, v1, u0, u1)))
    return rows * w + cols, live[rect]


def _camera_dirs(K: np.ndarray, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera-frame ray directions (n x 3, z = 1) through pixel positions (u, v)."""
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], 1)


# =========================================================================== shading

def _prim_surface(P: np.ndarray, ids: np.ndarray, prims: Prims):
    """Object coordinates (n x 3), hit face (n) and face uv (n x 2 metres) of hits P on primitives ids."""
    local = _to_local(P, ids, prims)
    half = prims.half[ids]
    face = _box_face(local, half)
    up = half[:, 1] - local[:, 1]
    u = np.where(face == 0, local[:, 2] + half[:, 2], local[:, 0] + half[:, 0])
    v = np.where(face == 1, local[:, 2] + half[:, 2], up)
    cyl = prims.kind[ids] == _CYLINDER
    if cyl.any():
        u[cyl] = half[cyl, 0] * (np.arctan2(local[cyl, 0], local[cyl, 2]) + np.pi)
        v[cyl] = up[cyl]
        face[cyl] = 0
    return local, face, np.stack([u, v], 1)


def _albedo(P: np.ndarray, hit: np.ndarray, prims: Prims, road: Road, foot: np.ndarray,
            s_guess: float) -> np.ndarray:
    """Surface colour (n x 3, 0..1) of hits P (n x 3 world) with ids ``hit`` (no sky)."""
    alb = np.zeros((len(P), 3))
    ground = hit == _HIT_GROUND
    if ground.any():
        alb[ground] = _ground_albedo(P[ground], road, foot[ground], s_guess)
    on_prim = np.nonzero(hit >= 0)[0]
    if len(on_prim):
        ids = hit[on_prim]
        local, face, uv = _prim_surface(P[on_prim], ids, prims)
        materials = prims.material[ids]
        for mat in np.unique(materials):
            sel = np.nonzero(materials == mat)[0]
            pid = ids[sel]
            surf = _Surface(uv[sel], face[sel], local[sel], foot[on_prim[sel]], prims.colour[pid],
                            prims.params[pid], prims.seed[pid], prims.half[pid])
            alb[on_prim[sel]] = _MATERIALS[int(mat)](surf)
    return alb


def _shade(origin: np.ndarray, dirs: np.ndarray, t: np.ndarray, hit: np.ndarray, prims: Prims, road: Road,
           pixel_angle: float, s_guess: float) -> np.ndarray:
    """Colours (n x 3, 0..1) of camera rays: Lambertian albedo x (ambient + sky fill + sun), sky gradient."""
    n_dir = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    elev = np.clip(-n_dir[:, 1], 0.0, 1.0)
    out = _mix(np.broadcast_to(_SKY_HORIZON, (len(dirs), 3)), _SKY_ZENITH, np.clip(elev / 0.5, 0, 1) ** 0.6)
    solid = np.nonzero(hit != _HIT_SKY)[0]
    if len(solid):
        dist = t[solid] * np.linalg.norm(dirs[solid], axis=1)
        P = origin + dirs[solid] * t[solid, None]
        normal = _normals(P, hit[solid], prims)
        cos_view = np.abs(np.einsum("ij,ij->i", normal, n_dir[solid]))
        foot = dist * pixel_angle / np.maximum(cos_view, 0.2)
        alb = _albedo(P, hit[solid], prims, road, foot, s_guess)
        light = _AMBIENT + _SKY_FILL * np.clip(-normal[:, 1], 0, 1) + _SUN_GAIN * np.clip(_dot3(normal, _SUN_DIR), 0, 1)
        out = out.copy()
        out[solid] = alb * light[:, None]
    return np.clip(out, 0.0, 1.0)


@dataclass
class View:
    """One rendered camera frame: rgb (H x W x 3 uint8), exact depth (H x W metres, 0 = sky or
    beyond max depth) and the id of the surface seen at each pixel centre (H x W: -1 sky,
    -2 ground, else the primitive index), with the primitives, pose and intrinsics it came from."""
    rgb: np.ndarray
    depth: np.ndarray
    hit: np.ndarray
    prims: Prims
    T_wc: np.ndarray
    K: np.ndarray


def render_view(prims: Prims, road: Road, T_wc: np.ndarray, K: np.ndarray, image_hw: tuple[int, int],
                max_depth_m: float, s_guess: float) -> View:
    """Render the camera with pose ``T_wc`` (4 x 4 camera-to-world) and intrinsics ``K`` (3 x 3)."""
    h, w = image_hw
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float64)
    dirs = _rotate(_camera_dirs(K, uu.ravel(), vv.ravel()), T_wc[:3, :3])
    origin = T_wc[:3, 3]
    t, hit = _cast(origin, dirs, prims, *_grid_pairs(_pixel_boxes(prims, T_wc, K), image_hw))
    pixel_angle = 1.0 / math.sqrt(K[0, 0] * K[1, 1])
    rgb = _shade(origin, dirs, t, hit, prims, road, pixel_angle, s_guess)
    depth = np.where((hit != _HIT_SKY) & (t <= max_depth_m), t, 0.0).reshape(h, w)
    return View(np.round(rgb * 255.0).astype(np.uint8).reshape(h, w, 3), depth, hit.reshape(h, w), prims, T_wc, K)


def surface_depth(view: View, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Depth (n metres, inf = sky) of the visible surface along the camera rays through sub-pixel
    positions (u, v: n) of ``view``.

    Each ray is intersected with the ground and with the primitives seen at the 4 pixel centres
    around it: exact unless a primitive narrower than a pixel shows between those centres (the
    point is then judged against what lies behind that primitive).
    """
    if len(u) == 0:
        return np.zeros(0)
    h, w = view.hit.shape
    dirs = _rotate(_camera_dirs(view.K, u, v), view.T_wc[:3, :3])
    u0 = np.clip(np.floor(u).astype(np.int64), 0, w - 1)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, h - 1)
    u1, v1 = np.minimum(u0 + 1, w - 1), np.minimum(v0 + 1, h - 1)
    ids = np.stack([view.hit[v0, u0], view.hit[v0, u1], view.hit[v1, u0], view.hit[v1, u1]], 1)
    ray = np.repeat(np.arange(len(u)), 4)
    prim = ids.ravel()
    keep = np.nonzero(prim >= 0)[0]
    t, _ = _cast(view.T_wc[:3, 3], dirs, view.prims, ray[keep], prim[keep])
    return t
