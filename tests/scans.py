"""Synthetic LiDAR scans shared by the tests and the benchmarks (benchmarks/ imports them from here).

`hdl64_like_scan` is HDL-64E-like: 64 rings x azimuth steps in ring-major order, as a driver delivers them;
ground at -1.73 m, building facades of random setback and height per 5-degree sector, 15 % of rays hitting
clutter in front of the facade, rays over a facade top or through a gap returning beyond 40 m (cropped, as in
KITTI).
"""
from __future__ import annotations

import numpy as np


def hdl64_like_scan(n_points: int, rng: np.random.Generator) -> np.ndarray:
    """(n_points, 4) float32 x, y, z, intensity of a structured synthetic scan in the sensor frame (m)."""
    rings = 64
    n_az = -(-n_points // rings)
    elev = np.deg2rad(np.linspace(-24.9, 2.0, rings))[:, None]                      # (64, 1)
    az = np.linspace(-np.pi, np.pi, n_az, endpoint=False)[None, :]                 # (1, n_az)
    sector = ((az + np.pi) / np.deg2rad(5.0)).astype(int) % 72
    setback = rng.uniform(6.0, 60.0, 72)[sector]                                   # facade distance, m
    top = rng.uniform(2.0, 15.0, 72)[sector]                                       # facade height, m
    horiz_ground = np.where(elev < 0, 1.73 / np.maximum(-np.tan(elev), 1e-9), np.inf)
    wall_z = setback * np.tan(elev)                                                # ray height at facade
    horiz = np.where(wall_z < top, np.minimum(setback, horiz_ground), horiz_ground)
    clutter = rng.random((rings, n_az)) < 0.15
    horiz = np.where(clutter, horiz * rng.uniform(0.2, 1.0, (rings, n_az)), horiz)
    horiz = np.where(np.isfinite(horiz), horiz, rng.uniform(60.0, 120.0, (rings, n_az)))
    horiz = horiz + rng.normal(0.0, 0.02, horiz.shape)
    x = horiz * np.cos(az)
    y = horiz * np.sin(az)
    z = horiz * np.tan(elev)
    pts = np.stack([x.ravel(), y.ravel(), z.ravel(), rng.random(x.size)], axis=1)[:n_points]
    return pts.astype(np.float32)
