"""Surface colours (albedo) of everything in a scene: the material ids, ``_Surface`` (hit points of
one material in face coordinates) and one texture function per material (facades, sidewalks, car
body / cabin / wheels, poles, signs, trunks, crowns: ``_MATERIALS``), plus the ground: asphalt
with lane markings and crosswalks on the carriageway, grass and soil on the verge."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .noise import _band, _cell_tint, _contrast, _fbm, _mix, _salted, _smoothstep, _stripes, _veins
from .road import Road

(_M_FACADE, _M_SIDEWALK, _M_CAR_BODY, _M_CAR_CABIN, _M_WHEELS, _M_POLE, _M_SIGN, _M_TRUNK,
 _M_CROWN) = range(9)


@dataclass
class _Surface:
    """Hit points of one material. uv: n x 2 face coordinates in metres (u along the face,
    v up from the object's bottom, or along z on top faces); face: n (0: local +-x normal,
    1: +-y, 2: +-z); local: n x 3 object coordinates; foot: n pixel footprints in metres."""
    uv: np.ndarray
    face: np.ndarray
    local: np.ndarray
    foot: np.ndarray
    colour: np.ndarray
    params: np.ndarray
    seed: np.ndarray
    half: np.ndarray

    def take(self, idx: np.ndarray) -> "_Surface":
        """The hit points ``idx``."""
        return _Surface(*(getattr(self, f)[idx] for f in
                          ("uv", "face", "local", "foot", "colour", "params", "seed", "half")))

    @property
    def face_length(self) -> np.ndarray:
        """Horizontal size (n metres) of the hit face along u."""
        return np.where(self.face == 0, 2.0 * self.half[:, 2], 2.0 * self.half[:, 0])


def _by_face(s: _Surface, top, sides) -> np.ndarray:
    """Evaluate material ``top`` on top/bottom faces and ``sides`` elsewhere: n x 3 colours."""
    out = np.zeros((len(s.face), 3))
    for mask, fn in ((s.face == 1, top), (s.face != 1, sides)):
        idx = np.nonzero(mask)[0]
        if len(idx):
            out[idx] = fn(s.take(idx))
    return out


def _facade_walls(s: _Surface) -> np.ndarray:
    """Plaster (stained) or brick walls with a grid of framed windows, cornices between floors."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    style, period, win_w, floor_h = s.params.T
    plaster = _contrast(_fbm([u, v], s.seed, 1.6, 6, foot), 2.4)
    stains = _smoothstep(0.52, 0.66, _fbm([u, 0.5 * v], _salted(s.seed, 3), 5.0, 2, foot))
    alb = s.colour * ((0.62 + 0.7 * plaster) * (1.0 - 0.3 * stains))[:, None]
    brick = np.nonzero(style > 0.5)[0]
    if len(brick):
        ub, vb, fb = u[brick], v[brick], foot[brick]
        row = np.floor(vb / 0.075)
        ushift = ub + 0.12 * np.mod(row, 2.0)
        mortar = 1.0 - (1.0 - _stripes(vb, 0.075, 0.012, fb)) * (1.0 - _stripes(ushift, 0.24, 0.012, fb))
        tint = _cell_tint([row.astype(np.int64), np.floor(ushift / 0.24).astype(np.int64)], s.seed[brick], 0.075, fb)
        grain = _contrast(_fbm([ub, vb], _salted(s.seed[brick], 7), 0.8, 5, fb), 2.0)
        bricks = s.colour[brick] * (0.45 + 0.6 * tint + 0.5 * grain)[:, None]
        alb[brick] = _mix(bricks, np.array([0.72, 0.70, 0.66]), np.clip(mortar, 0, 1))
    height = 2.0 * s.half[:, 1]
    margin = 0.5 * np.mod(s.face_length, period) + 0.5 * (period - win_w)
    win_h = 0.5 * floor_h
    rows_ok = _band(v, 0.5, height - 1.0, foot)
    win = _stripes(u - margin, period, win_w, foot) * _stripes(v - 0.9, floor_h, win_h, foot) * rows_ok
    frame = _stripes(u - margin + 0.08, period, win_w + 0.16, foot) * \
        _stripes(v - 0.82, floor_h, win_h + 0.16, foot) * rows_ok
    frame = np.clip(frame - win, 0.0, 1.0)
    cornice = _stripes(v + 0.1, floor_h, 0.2, foot) * 0.3
    reflection = _contrast(_fbm([u, v], _salted(s.seed, 11), 2.5, 4, foot), 2.4)
    sky_tint = 0.12 * v / np.maximum(height, 1.0)
    glass = np.array([0.10, 0.13, 0.18]) * (0.5 + 1.8 * reflection)[:, None] + sky_tint[:, None]
    walls = alb * (1.0 - cornice)[:, None]
    walls = _mix(walls, np.array([0.88, 0.88, 0.86]), frame)
    return _mix(walls, glass, win)


def _gravel(s: _Surface) -> np.ndarray:
    """Roof gravel: n x 3 colours."""
    grain = _contrast(_fbm([s.uv[:, 0], s.uv[:, 1]], s.seed, 0.8, 5, s.foot), 2.0)
    return np.array([0.32, 0.31, 0.30]) * (0.5 + 1.0 * grain)[:, None]


def _mat_facade(s: _Surface) -> np.ndarray:
    """Buildings: walls with windows, gravel roofs."""
    return _by_face(s, _gravel, _facade_walls)


def _paving(s: _Surface) -> np.ndarray:
    """Paving tiles: grout lines and a random tint per tile."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    tile = s.params[:, 0]
    grout = 1.0 - (1.0 - _stripes(u, tile, 0.02, foot)) * (1.0 - _stripes(v, tile, 0.02, foot))
    tint = _cell_tint([np.floor(u / tile).astype(np.int64), np.floor(v / tile).astype(np.int64)], s.seed, tile, foot)
    grain = _contrast(_fbm([u, v], _salted(s.seed, 3), 0.9, 6, foot), 2.2)
    paving = s.colour * (0.45 + 0.6 * tint + 0.45 * grain)[:, None]
    return _mix(paving, np.array([0.22, 0.21, 0.20]), np.clip(grout, 0, 1))


def _concrete(s: _Surface) -> np.ndarray:
    """Curb concrete: n x 3 colours."""
    grain = _contrast(_fbm([s.uv[:, 0], s.uv[:, 1]], _salted(s.seed, 5), 0.5, 5, s.foot), 2.2)
    return np.array([0.68, 0.67, 0.64]) * (0.6 + 0.6 * grain)[:, None]


def _mat_sidewalk(s: _Surface) -> np.ndarray:
    """Paving on top, concrete curb on the sides."""
    return _by_face(s, _paving, _concrete)


def _mat_car_body(s: _Surface) -> np.ndarray:
    """Painted body: door seams and a trim line on the sides, lights and grille front and back."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    length, width = 2.0 * s.half[:, 2], 2.0 * s.half[:, 0]
    paint = s.colour * (0.75 + 0.5 * _fbm([u, v], s.seed, 0.9, 5, foot))[:, None]
    side = s.face == 0
    seams = (_band(u, 0.45 * length - 0.02, 0.45 * length + 0.02, foot) +
             _band(u, 0.7 * length - 0.02, 0.7 * length + 0.02, foot) +
             _band(v, 0.30, 0.36, foot)) * side
    ends = s.face == 2
    lights = (_band(u, 0.1, 0.4, foot) + _band(u, width - 0.4, width - 0.1, foot)) * _band(v, 0.40, 0.56, foot) * ends
    grille = _band(u, 0.55, width - 0.55, foot) * _band(v, 0.18, 0.36, foot) * ends
    lamp = np.where((s.params[:, 0] > 0.5)[:, None], [0.95, 0.92, 0.80], [0.80, 0.10, 0.08])
    out = _mix(paint, np.array([0.06, 0.06, 0.06]), np.clip(seams + grille, 0, 1))
    return _mix(out, lamp, np.clip(lights, 0, 1))


def _car_roof(s: _Surface) -> np.ndarray:
    """Car roof in the body colour: n x 3 colours."""
    return s.colour * (0.8 + 0.4 * _fbm([s.uv[:, 0], s.uv[:, 1]], _salted(s.seed, 2), 0.7, 4, s.foot))[:, None]


def _car_glass(s: _Surface) -> np.ndarray:
    """Tinted glass with pillars."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    length = s.face_length
    reflection = _contrast(_fbm([u, v], s.seed, 0.8, 4, foot), 2.4)
    glass = np.array([0.08, 0.10, 0.13]) * (0.4 + 2.0 * reflection)[:, None]
    pillars = np.clip(_band(u, 0.0, 0.12, foot) + _band(u, length - 0.12, length, foot) +
                      _band(u, 0.5 * length - 0.06, 0.5 * length + 0.06, foot), 0, 1)
    return _mix(glass, s.colour, pillars)


def _mat_car_cabin(s: _Surface) -> np.ndarray:
    """Car cabin: glass and pillars on the sides, painted roof."""
    return _by_face(s, _car_roof, _car_glass)


def _mat_wheels(s: _Surface) -> np.ndarray:
    """Dark tyres with lighter rims at the wheel positions."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    length = s.face_length
    rubber = np.array([0.07, 0.07, 0.07]) * (0.5 + 1.0 * _fbm([u, v], s.seed, 0.3, 4, foot))[:, None]
    rims = (_band(u, 0.35, 0.75, foot) + _band(u, length - 0.75, length - 0.35, foot)) * _band(v, 0.08, 0.26, foot)
    return _mix(rubber, np.array([0.55, 0.55, 0.56]), np.clip(rims * (s.face == 0), 0, 1))


def _mat_pole(s: _Surface) -> np.ndarray:
    """Metal with dark rings every metre."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    metal = s.colour * (0.6 + 0.8 * _fbm([u, v], s.seed, 0.4, 4, foot))[:, None]
    return _mix(metal, np.array([0.12, 0.12, 0.12]), _stripes(v, 1.0, 0.1, foot))


def _mat_sign(s: _Surface) -> np.ndarray:
    """A coloured plate with a white border and a dark pictogram."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    size = s.face_length
    hgt = 2.0 * s.half[:, 1]
    border = 1.0 - _band(u, 0.06, size - 0.06, foot) * _band(v, 0.06, hgt - 0.06, foot)
    glyph = _stripes(u - 0.5 * size, size, 0.5 * size, foot) * _stripes(v - 0.5 * hgt, hgt, 0.5 * hgt, foot)
    glyph = glyph * _band(u, 0.2 * size, 0.8 * size, foot) * _band(v, 0.2 * hgt, 0.8 * hgt, foot)
    out = _mix(s.colour, np.array([0.95, 0.95, 0.95]), np.clip(border, 0, 1))
    return _mix(out, np.array([0.05, 0.05, 0.05]), glyph)


def _mat_trunk(s: _Surface) -> np.ndarray:
    """Bark: noise stretched along the trunk."""
    u, v, foot = s.uv[:, 0], s.uv[:, 1], s.foot
    bark = _contrast(_fbm([4.0 * u, 0.5 * v], s.seed, 0.6, 5, foot), 2.4)
    return s.colour * (0.4 + 1.0 * bark)[:, None]


def _mat_crown(s: _Surface) -> np.ndarray:
    """Foliage: contrasty 3D noise on the crown."""
    p, foot = s.local, s.foot
    leaves = _contrast(_fbm([p[:, 0], p[:, 1], p[:, 2]], s.seed, 0.9, 5, foot), 2.6)
    return s.colour * (0.3 + 1.1 * leaves)[:, None]


_MATERIALS = {_M_FACADE: _mat_facade, _M_SIDEWALK: _mat_sidewalk, _M_CAR_BODY: _mat_car_body,
              _M_CAR_CABIN: _mat_car_cabin, _M_WHEELS: _mat_wheels, _M_POLE: _mat_pole,
              _M_SIGN: _mat_sign, _M_TRUNK: _mat_trunk, _M_CROWN: _mat_crown}


def _asphalt(x: np.ndarray, z: np.ndarray, s: np.ndarray, d: np.ndarray, road: Road, seed: np.ndarray,
             foot: np.ndarray) -> np.ndarray:
    """Asphalt grain, repair patches and tar seams; dashed centre line, lane lines, parking-bay
    lines and crosswalks (all in road coordinates s, d)."""
    grain = _contrast(_fbm([x, z], seed, 0.9, 7, foot, gain=0.75), 2.4)
    patches = _smoothstep(0.56, 0.59, _fbm([x, z], _salted(seed, 1), 6.0, 2, foot))
    seams = _veins(x, z, _salted(seed, 6), 4.0, 0.05, foot)
    grey = (0.17 + 0.24 * grain) * (1.0 - 0.3 * patches) * (1.0 - 0.5 * seams)
    asphalt = grey[:, None] * np.array([1.0, 1.0, 1.03])
    ad = np.abs(d)
    paint = _band(d, -0.07, 0.07, foot) * _stripes(s, 9.0, 3.0, foot)
    paint += _band(ad, road.lane_width - 0.07, road.lane_width + 0.07, foot)
    paint += _band(ad, road.lane_width, road.half_width - 0.25, foot) * _stripes(s, 6.0, 0.12, foot)
    for s_cw in road.crosswalks:
        paint += _band(s, s_cw, s_cw + 4.0, foot) * _band(ad, 0.0, road.lane_width, foot) * _stripes(d, 1.0, 0.5, foot)
    wear = 0.75 + 0.4 * _fbm([x, z], _salted(seed, 2), 0.5, 4, foot)
    return _mix(asphalt, np.array([0.88, 0.88, 0.85]) * wear[:, None], np.clip(paint, 0, 1))


def _verge(x: np.ndarray, z: np.ndarray, seed: np.ndarray, foot: np.ndarray) -> np.ndarray:
    """Grass with patches of soil."""
    blades = _contrast(_fbm([x, z], _salted(seed, 3), 0.8, 7, foot), 2.2)
    grains = _contrast(_fbm([x, z], _salted(seed, 4), 0.5, 5, foot), 2.0)
    grass = np.array([0.26, 0.42, 0.16]) * (0.3 + 1.3 * blades)[:, None]
    soil = np.array([0.42, 0.35, 0.26]) * (0.5 + 1.0 * grains)[:, None]
    return _mix(grass, soil, _smoothstep(0.5, 0.6, _fbm([x, z], _salted(seed, 5), 5.0, 2, foot)))


def _ground_albedo(P: np.ndarray, road: Road, foot: np.ndarray, s_guess: float) -> np.ndarray:
    """Colours (n x 3) of world points on the ground (P: n x 3, y = 0): the carriageway
    (|d| < half_width) or the verge beyond the sidewalks."""
    x, z = P[:, 0], P[:, 2]
    s, d = road.to_road(x, z, s_guess)
    seed = np.full(x.shape, road.seed, dtype=np.uint64)
    out = np.zeros((len(x), 3))
    on_road = np.abs(d) < road.half_width
    r, g = np.nonzero(on_road)[0], np.nonzero(~on_road)[0]
    if len(r):
        out[r] = _asphalt(x[r], z[r], s[r], d[r], road, seed[r], foot[r])
    if len(g):
        out[g] = _verge(x[g], z[g], seed[g], foot[g])
    return out

