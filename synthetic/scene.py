"""Scene layout of one drive: ``Prims`` (packed analytic primitives: boxes, vertical cylinders,
spheres) and their builder, the static street furniture (sidewalk slabs, parked cars, buildings,
poles, signs, trees), moving cars, the ego camera trajectory, and ``DriveScene`` /
``build_drive_scene`` tying them together per frame."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .config import CAMERA_HEIGHT_M
from .geometry import _rigid, _rot_x, _rot_y, _rot_z
from .materials import (_M_CAR_BODY, _M_CAR_CABIN, _M_CROWN, _M_FACADE, _M_POLE, _M_SIDEWALK, _M_SIGN,
                        _M_TRUNK, _M_WHEELS)
from .road import Road, _make_road

_BOX, _CYLINDER, _SPHERE = 0, 1, 2


_PRIM_FIELDS = ("kind", "material", "centre", "half", "yaw", "colour", "params", "seed")


@dataclass
class Prims:
    """n analytic primitives. ``centre`` n x 3 world metres; ``half`` n x 3 half extents in the
    object frame (x across, y down, z along; cylinders (r, h/2, r), spheres (r, r, r)); ``yaw``
    n radians about the world vertical (object frame = R_y(yaw)); colour n x 3 in 0..1;
    params n x 4 material parameters; seed n uint64 texture seeds."""
    kind: np.ndarray
    material: np.ndarray
    centre: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    colour: np.ndarray
    params: np.ndarray
    seed: np.ndarray

    def __len__(self) -> int:
        return len(self.kind)

    def take(self, idx: np.ndarray) -> "Prims":
        """The primitives ``idx``."""
        return Prims(*(getattr(self, f)[idx] for f in _PRIM_FIELDS))

    @staticmethod
    def concat(parts: list["Prims"]) -> "Prims":
        """All primitives of ``parts``, in order."""
        return Prims(*(np.concatenate([getattr(p, f) for p in parts]) for f in _PRIM_FIELDS))


class _PrimBuilder:
    """Collects primitives row by row, then packs them into a ``Prims``."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self.rows: list[tuple] = []
        self.s_along: list[float] = []

    def add(self, kind: int, material: int, centre, half, yaw: float, colour, s_along: float,
            params=(0.0, 0.0, 0.0, 0.0)) -> None:
        """One primitive (fields as in ``Prims``; ``s_along``: its road position, metres)."""
        self.rows.append((kind, material, centre, half, yaw, colour, params, int(self.rng.integers(1, 2 ** 62))))
        self.s_along.append(s_along)

    def build(self) -> tuple[Prims, np.ndarray]:
        """The primitives and their road positions (n metres)."""
        if not self.rows:
            empty = Prims(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                          np.zeros(0), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros(0, np.uint64))
            return empty, np.zeros(0)
        cols = list(zip(*self.rows))
        prims = Prims(np.array(cols[0], np.int64), np.array(cols[1], np.int64), np.array(cols[2], np.float64),
                      np.array(cols[3], np.float64), np.array(cols[4], np.float64), np.array(cols[5], np.float64),
                      np.array(cols[6], np.float64), np.array(cols[7], np.uint64))
        return prims, np.array(self.s_along)


_CAR_COLOURS = np.array([[0.75, 0.75, 0.78], [0.10, 0.10, 0.12], [0.60, 0.08, 0.07], [0.12, 0.22, 0.50],
                         [0.85, 0.85, 0.82], [0.35, 0.36, 0.38], [0.15, 0.35, 0.20], [0.70, 0.55, 0.15]])
_WALL_COLOURS = np.array([[0.86, 0.80, 0.66], [0.90, 0.88, 0.84], [0.62, 0.62, 0.62], [0.80, 0.62, 0.38],
                          [0.78, 0.62, 0.58], [0.66, 0.72, 0.74]])
_BRICK_COLOURS = np.array([[0.55, 0.25, 0.17], [0.62, 0.35, 0.22], [0.45, 0.22, 0.18]])
_SIGN_COLOURS = np.array([[0.80, 0.08, 0.08], [0.08, 0.25, 0.70], [0.90, 0.75, 0.10], [0.10, 0.50, 0.25]])


def _add_car(b: _PrimBuilder, x: float, z: float, yaw: float, length: float, width: float,
             colour, s_along: float, front_lights: float) -> None:
    """A car as three boxes: wheel band, body, cabin (object z along the car)."""
    fwd = np.array([math.sin(yaw), 0.0, math.cos(yaw)])
    base = np.array([x, 0.0, z])
    b.add(_BOX, _M_WHEELS, base + [0, -0.16, 0], (width / 2 - 0.08, 0.16, length / 2 - 0.25), yaw,
          (0.1, 0.1, 0.1), s_along)
    b.add(_BOX, _M_CAR_BODY, base + [0, -0.66, 0], (width / 2, 0.34, length / 2), yaw, colour, s_along,
          (front_lights, 0, 0, 0))
    b.add(_BOX, _M_CAR_CABIN, base + [0, -1.24, 0] - 0.08 * length * fwd, (width / 2 - 0.09, 0.24, 0.26 * length),
          yaw, colour, s_along)


def _build_static(rng: np.random.Generator, road: Road, s_lo: float, s_hi: float) -> tuple[Prims, np.ndarray]:
    """Sidewalks, parked cars, buildings, poles, signs and trees along both sides of the road."""
    b = _PrimBuilder(rng)
    hw, sw, ch = road.half_width, road.sidewalk_width, road.curb_height
    tile = rng.uniform(0.3, 0.5)
    slab_len = 4.0
    for side in (-1.0, 1.0):
        for s in np.arange(s_lo, s_hi, slab_len):
            x, z, psi = road.to_world(s + slab_len / 2, side * (hw + sw / 2))
            b.add(_BOX, _M_SIDEWALK, (x, -ch / 2, z), (sw / 2, ch / 2, slab_len / 2 + 0.2), psi,
                  np.array([0.62, 0.60, 0.57]) * rng.uniform(0.85, 1.1), s, (tile, 0, 0, 0))
        s = s_lo + rng.uniform(0, 5)
        while s < s_hi:  # parked cars; the left side faces the oncoming direction
            length = rng.uniform(3.8, 4.8)
            if rng.random() < 0.65:
                x, z, psi = road.to_world(s + length / 2, side * (hw - 1.1 + rng.uniform(-0.1, 0.1)))
                yaw = psi + rng.uniform(-0.04, 0.04) + (math.pi if side < 0 else 0.0)
                _add_car(b, x, z, yaw, length, rng.uniform(1.7, 1.9), _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
                         * rng.uniform(0.85, 1.1), s, float(side > 0))
            s += length + rng.uniform(0.8, 3.0)
        s = s_lo
        while s < s_hi:  # buildings, sometimes with a taller row behind
            length = rng.uniform(8.0, 22.0)
            if rng.random() < 0.9:
                setback = rng.uniform(0.5, 6.0)
                depth, height = rng.uniform(8.0, 14.0), rng.uniform(5.0, 18.0)
                _add_building(b, rng, road, s + length / 2, side, hw + sw + setback, length, depth, height)
                if rng.random() < 0.4:
                    _add_building(b, rng, road, s + length / 2, side, hw + sw + setback + depth + rng.uniform(3, 12),
                                  length, rng.uniform(8, 14), rng.uniform(12.0, 28.0))
            s += length + (0.0 if rng.random() < 0.6 else rng.uniform(2.0, 9.0))
        s = s_lo + rng.uniform(0, 20)
        while s < s_hi:  # poles near the curb, with a sign or a lamp arm
            x, z, psi = road.to_world(s, side * (hw + 0.45))
            pole_h = rng.uniform(4.0, 7.5)
            grey = rng.uniform(0.35, 0.6)
            b.add(_BOX, _M_POLE, (x, -ch - pole_h / 2, z), (0.07, pole_h / 2, 0.07), psi, (grey, grey, grey * 1.03), s)
            if rng.random() < 0.5:
                b.add(_BOX, _M_SIGN, (x, -ch - 2.4, z), (0.35, 0.35, 0.03), psi,
                      _SIGN_COLOURS[rng.integers(len(_SIGN_COLOURS))], s)
            else:
                ax, az, _ = road.to_world(s, side * (hw - 0.6))
                b.add(_BOX, _M_POLE, ((x + ax) / 2, -ch - pole_h + 0.1, (z + az) / 2), (0.55, 0.06, 0.06), psi,
                      (grey, grey, grey), s)
            s += rng.uniform(18.0, 40.0)
        s = s_lo + rng.uniform(0, 15)
        while s < s_hi:  # trees on the sidewalk
            x, z, _ = road.to_world(s, side * (hw + sw - rng.uniform(0.6, 1.2)))
            trunk_h, r_trunk, r_crown = rng.uniform(2.2, 3.8), rng.uniform(0.14, 0.28), rng.uniform(1.4, 2.8)
            b.add(_CYLINDER, _M_TRUNK, (x, -ch - trunk_h / 2, z), (r_trunk, trunk_h / 2, r_trunk), 0.0,
                  np.array([0.36, 0.26, 0.17]) * rng.uniform(0.8, 1.15), s)
            green = np.array([0.20, 0.38, 0.12]) * rng.uniform(0.75, 1.2, 3)
            b.add(_SPHERE, _M_CROWN, (x, -ch - trunk_h - 0.6 * r_crown, z), (r_crown,) * 3, 0.0, green, s)
            s += rng.uniform(10.0, 30.0)
    return b.build()


def _add_building(b: _PrimBuilder, rng: np.random.Generator, road: Road, s_centre: float, side: float,
                  front_d: float, length: float, depth: float, height: float) -> None:
    x, z, psi = road.to_world(s_centre, side * (front_d + depth / 2))
    brick = rng.random() < 0.35
    colour = (_BRICK_COLOURS[rng.integers(len(_BRICK_COLOURS))] if brick
              else _WALL_COLOURS[rng.integers(len(_WALL_COLOURS))]) * rng.uniform(0.85, 1.08)
    params = (float(brick), rng.uniform(2.4, 3.6), rng.uniform(1.0, 1.6), rng.uniform(2.8, 3.4))
    b.add(_BOX, _M_FACADE, (x, -height / 2, z), (depth / 2, height / 2, length / 2), psi, colour, s_centre, params)


@dataclass
class _Mover:
    """A car driving along a lane: road position s0 + v k at frame k (``direction`` +1 with the
    ego car in its lane, -1 oncoming in the other lane)."""
    s0: float
    speed: float
    direction: float
    length: float
    width: float
    colour: np.ndarray
    seed: int


@dataclass
class DriveScene:
    """Everything needed to render one drive: road, static primitives (and their road position
    ``static_s``, metres), moving cars, and the image_02 camera-to-world pose of every frame."""
    road: Road
    static: Prims
    static_s: np.ndarray
    movers: list
    poses: np.ndarray
    s_cam: np.ndarray
    speed: float

    def state(self, frame: int, scene_range_m: float) -> Prims:
        """Primitives within ``scene_range_m`` (along the road) of the camera at ``frame``, with
        the moving cars placed at that frame's time."""
        near = np.abs(self.static_s - self.s_cam[frame]) < scene_range_m + 25.0
        parts = [self.static.take(np.nonzero(near)[0])]
        for m in self.movers:
            # the same texture seeds every frame: the texture moves with the car
            b = _PrimBuilder(np.random.default_rng(m.seed))
            s = m.s0 + m.direction * m.speed * frame
            x, z, psi = self.road.to_world(s, m.direction * 0.5 * self.road.lane_width)
            _add_car(b, x, z, psi + (0.0 if m.direction > 0 else math.pi), m.length, m.width, m.colour, s, 1.0)
            parts.append(b.build()[0])
        return Prims.concat(parts)


def _ego_trajectory(rng: np.random.Generator, road: Road, n_frames: int) -> tuple[np.ndarray, np.ndarray, float]:
    """Camera-to-world poses (N x 4 x 4) of image_02 driving in the right lane at ~1 m/frame with
    a gentle lateral drift, small pitch/roll and bounce; also the arc length per frame and the speed."""
    speed = rng.uniform(0.9, 1.1)
    ph = rng.uniform(0, 2 * np.pi, 6)
    k = np.arange(n_frames)
    step = speed * (1.0 + 0.04 * np.sin(2 * np.pi * k / 17.0 + ph[0]))
    s = np.concatenate([[0.0], np.cumsum(step[:-1])])
    d = 0.5 * road.lane_width + 0.15 * np.sin(2 * np.pi * s / 45.0 + ph[1])
    dd_ds = 0.15 * 2 * np.pi / 45.0 * np.cos(2 * np.pi * s / 45.0 + ph[1])
    x, z, psi = road.to_world(s, d)
    yaw = psi + np.arctan(dd_ds)
    poses = np.zeros((n_frames, 4, 4))
    for i in range(n_frames):
        R = _rot_y(yaw[i]) @ _rot_x(math.radians(0.4) * math.sin(2 * np.pi * i / 23.0 + ph[2])) \
            @ _rot_z(math.radians(0.25) * math.sin(2 * np.pi * i / 29.0 + ph[3]))
        y = -CAMERA_HEIGHT_M + 0.01 * math.sin(2 * np.pi * i / 11.0 + ph[4])
        poses[i] = _rigid(R, [x[i], y, z[i]])
    return poses, s, float(speed)


def build_drive_scene(seed_seq: list[int], n_frames: int, moving_cars: int, scene_range_m: float) -> DriveScene:
    """Procedural street, objects and ego trajectory of one drive (deterministic in ``seed_seq``)."""
    rng = np.random.default_rng(seed_seq)
    s_lo, s_hi = -scene_range_m - 30.0, 1.2 * n_frames + scene_range_m + 30.0
    road = _make_road(rng, s_lo - 20.0, s_hi + 20.0)
    static, static_s = _build_static(rng, road, s_lo, s_hi)
    poses, s_cam, speed = _ego_trajectory(rng, road, n_frames)
    movers = []
    for i in range(moving_cars):
        direction = 1.0 if i % 2 else -1.0
        if direction > 0:  # ahead in the ego lane, about as fast as the ego car
            s0, v = rng.uniform(18.0, 40.0), speed * rng.uniform(0.9, 1.1)
        else:
            s0, v = rng.uniform(20.0, 20.0 + 1.2 * n_frames + 40.0), rng.uniform(0.6, 1.4)
        movers.append(_Mover(s0, v, direction, rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9),
                             _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], int(rng.integers(1, 2 ** 61))))
    return DriveScene(road, static, static_s, movers, poses, s_cam, speed)
