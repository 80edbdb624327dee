"""Procedural texture primitives: splitmix64 lattice hashing, seeded value noise, footprint-
filtered fractal noise (fbm, like a mip-map), box-filtered stripes and bands (exact
antialiasing), per-cell tints, noise veins, contrast and colour blending. Pure functions of
coordinates, seeds and pixel footprints; the materials are built from them."""
from __future__ import annotations

import numpy as np

_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)
_AXIS_KEYS = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0x165667B19E3779F9))
_SHIFTS = (np.uint64(30), np.uint64(27), np.uint64(31), np.uint64(11))
_UNIT = 1.0 / 9007199254740992.0  # 2^-53


def _mix64(h: np.ndarray) -> np.ndarray:
    """splitmix64 finaliser on a uint64 array (wrapping arithmetic)."""
    h = h ^ (h >> _SHIFTS[0])
    h = h * _MIX1
    h = h ^ (h >> _SHIFTS[1])
    h = h * _MIX2
    return h ^ (h >> _SHIFTS[2])


def _hash_unit(cells: list[np.ndarray], seed: np.ndarray) -> np.ndarray:
    """Hash of integer lattice cells (D arrays of n int64) and n uint64 seeds -> n floats in [0, 1)."""
    h = seed
    for axis, cell in enumerate(cells):
        h = h + cell.astype(np.uint64) * _AXIS_KEYS[axis]
    return (_mix64(h) >> _SHIFTS[3]).astype(np.float64) * _UNIT


def _salted(seed: np.ndarray, salt: int) -> np.ndarray:
    """n uint64 seeds -> n derived seeds, one independent stream per ``salt``."""
    return _mix64(seed ^ np.uint64(salt))


def _lattice_tables() -> tuple[np.ndarray, np.ndarray]:
    """Read-only permutation (1024 ints) and lattice values (1024 floats in [0, 1)) of the value noise."""
    perm = np.random.default_rng(0x5EED).permutation(_LATTICE_SIZE).astype(np.intp)
    values = np.random.default_rng(0x5EED + 1).random(_LATTICE_SIZE)
    perm.setflags(write=False)
    values.setflags(write=False)
    return perm, values


_LATTICE_SIZE = 1024
_PERM, _LATTICE = _lattice_tables()


def _value_noise(coords: list[np.ndarray], seed: np.ndarray) -> np.ndarray:
    """Smooth value noise: D arrays of n lattice coordinates -> n values in [0, 1).

    Lattice values come from a hashed permutation table (Perlin's scheme); each seed shifts the
    lattice by its own offset, so surfaces with different seeds show unrelated noise.
    """
    offset = _mix64(seed)
    cells, weights = [], []
    for axis, c in enumerate(coords):
        base = np.floor(c)
        f = c - base
        weights.append(f * f * (3.0 - 2.0 * f))
        shift = ((offset >> np.uint64(16 * axis)) & np.uint64(0xFFFF)).astype(np.intp)
        cells.append(base.astype(np.intp) + shift)
    out = np.zeros(coords[0].shape)
    mask = _LATTICE_SIZE - 1
    for corner in range(1 << len(coords)):
        h = weight = None
        for axis in range(len(coords)):
            bit = (corner >> axis) & 1
            idx = cells[axis] + bit if h is None else h + cells[axis] + bit
            h = _PERM.take(idx & mask)
            w = weights[axis] if bit else 1.0 - weights[axis]
            weight = w if weight is None else weight * w
        out += weight * _LATTICE.take(h)
    return out


def _smoothstep(edge0: float, edge1: float, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 (x <= edge0) to 1 (x >= edge1), elementwise."""
    t = np.clip((x - edge0) / (edge1 - edge0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _lod(size_m, foot_m: np.ndarray) -> np.ndarray:
    """Visibility 0..1 of detail of ``size_m`` metres under a pixel footprint of ``foot_m`` metres:
    1 from 3 pixels per feature, 0 below 1.5 (it would alias)."""
    return _smoothstep(1.5, 3.0, size_m / foot_m)


def _fbm(coords: list[np.ndarray], seed: np.ndarray, wavelength_m: float, n_octaves: int,
         foot_m: np.ndarray, gain: float = 0.55) -> np.ndarray:
    """Footprint-filtered multi-octave value noise: n values around 0.5 (octaves too fine for the
    pixel footprint fade to their mean, like a mip-map). coords in metres."""
    n = coords[0].shape[0]
    total = np.zeros(n)
    norm, amp, lam = 0.0, 1.0, wavelength_m
    for octave in range(n_octaves):
        visible = _lod(lam, foot_m)
        total += 0.5 * amp
        live = np.nonzero(visible > 0)[0]
        if len(live):
            noise = _value_noise([c[live] / lam for c in coords], _salted(seed[live], octave + 1))
            total[live] += amp * visible[live] * (noise - 0.5)
        norm += amp
        amp *= gain
        lam *= 0.5
    return total / norm


def _contrast(x: np.ndarray, gain: float) -> np.ndarray:
    """Stretch values around 0.5 by ``gain``, clipped to 0..1."""
    return np.clip(0.5 + gain * (x - 0.5), 0.0, 1.0)


def _stripes(x: np.ndarray, period, width, foot_m: np.ndarray) -> np.ndarray:
    """Box-filtered periodic indicator of ``[k period, k period + width)``: the fraction of the
    footprint ``[x - foot/2, x + foot/2]`` that lies on a stripe (exact antialiasing)."""
    w = np.maximum(foot_m, 1e-4)

    def integral(y):
        return np.floor(y / period) * width + np.minimum(np.mod(y, period), width)
    return np.clip((integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w, 0.0, 1.0)


def _band(x: np.ndarray, lo, hi, foot_m: np.ndarray) -> np.ndarray:
    """Box-filtered indicator of ``lo <= x < hi``."""
    w = np.maximum(foot_m, 1e-4)

    def integral(y):
        return np.clip(y - lo, 0.0, np.maximum(hi - lo, 0.0))
    return (integral(x + 0.5 * w) - integral(x - 0.5 * w)) / w


def _cell_tint(cells: list[np.ndarray], seed: np.ndarray, cell_m, foot_m: np.ndarray) -> np.ndarray:
    """A random value per cell around 0.5, faded to 0.5 where cells shrink below ~2 pixels."""
    return 0.5 + _lod(cell_m, foot_m) * (_hash_unit(cells, seed) - 0.5)


def _veins(x: np.ndarray, y: np.ndarray, seed: np.ndarray, wavelength_m: float, width_m: float,
           foot_m: np.ndarray) -> np.ndarray:
    """Thin curvy lines (cracks, tar seams) along an iso-line of low-frequency noise: 0..1."""
    n = _fbm([x, y], seed, wavelength_m, 3, foot_m)
    # |n - 0.5| grows ~ 1/wavelength per metre: width_m in metres -> noise units
    return (1.0 - _smoothstep(0.0, 0.6 * width_m / wavelength_m, np.abs(n - 0.5))) * _lod(width_m * 4, foot_m)


def _mix(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Blend n x 3 colours (or broadcastable) with n weights: (1 - w) a + w b."""
    return a * (1.0 - w)[:, None] + b * w[:, None]
