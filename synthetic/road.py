"""The street: ``Road`` (a smooth centreline sampled by arc length, road <-> world coordinates,
lane / sidewalk / curb dimensions, crosswalk positions) and its random construction."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Road:
    """A street along a smooth centreline, sampled every ``ds`` metres of arc length.

    Road coordinates: ``s`` arc length (metres), ``d`` signed lateral offset (metres, + right).
    The carriageway spans ``|d| < half_width``: a driving lane each side of the centre line
    (``|d| < lane_width``) and a parking lane out to the curb.
    """
    s: np.ndarray
    x: np.ndarray
    z: np.ndarray
    heading: np.ndarray
    half_width: float
    lane_width: float
    sidewalk_width: float
    curb_height: float
    crosswalks: np.ndarray
    seed: int

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline (x, z) and heading (radians, 0 = +z) at arc lengths ``s`` (n metres)."""
        return (np.interp(s, self.s, self.x), np.interp(s, self.s, self.z), np.interp(s, self.s, self.heading))

    def to_world(self, s, d) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """World (x, z) of road coordinates (s, d) and the road heading there."""
        cx, cz, psi = self.at(np.asarray(s, dtype=np.float64))
        return cx + d * np.cos(psi), cz - d * np.sin(psi), psi

    def to_road(self, x: np.ndarray, z: np.ndarray, s_guess: float) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates (s, d) of world points (x, z): Newton steps onto the centreline."""
        s = np.full(x.shape, float(s_guess))
        for _ in range(5):
            cx, cz, psi = self.at(s)
            s = s + (x - cx) * np.sin(psi) + (z - cz) * np.cos(psi)
        cx, cz, psi = self.at(s)
        return s, (x - cx) * np.cos(psi) - (z - cz) * np.sin(psi)


def _make_road(rng: np.random.Generator, s_lo: float, s_hi: float) -> Road:
    """A centreline whose curvature stays below 1/200 m^-1 (gentle turns)."""
    ds = 0.5
    s = np.arange(s_lo, s_hi + ds, ds)
    heading = np.full(s.shape, rng.uniform(-0.2, 0.2))
    for lo, hi in ((180.0, 400.0), (70.0, 150.0)):
        wavelength = rng.uniform(lo, hi)
        kappa = rng.uniform(1 / 900, 1 / 400)  # peak curvature of this term, 1/m
        heading += kappa * wavelength / (2 * np.pi) * np.sin(2 * np.pi * s / wavelength + rng.uniform(0, 2 * np.pi))
    x = np.concatenate([[0.0], np.cumsum(0.5 * (np.sin(heading[1:]) + np.sin(heading[:-1])) * ds)])
    z = np.concatenate([[0.0], np.cumsum(0.5 * (np.cos(heading[1:]) + np.cos(heading[:-1])) * ds)])
    i0 = int(np.argmin(np.abs(s)))
    x, z = x - x[i0], z - z[i0]
    lane = rng.uniform(3.2, 3.6)
    spacing = rng.uniform(60.0, 110.0)
    crosswalks = np.arange(s_lo + rng.uniform(10, spacing), s_hi, spacing)
    return Road(s=s, x=x, z=z, heading=heading, half_width=lane + rng.uniform(2.0, 2.4), lane_width=lane,
                sidewalk_width=rng.uniform(2.2, 4.0), curb_height=rng.uniform(0.11, 0.16),
                crosswalks=crosswalks, seed=int(rng.integers(1, 2 ** 62)))
