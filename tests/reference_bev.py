"""The reference BEV images: the obvious np.unique implementation of models/bev.py's semantics (paper Eq. 3-6
with the official BEVPlace++ geometry of zjuluolun/BEVPlace2, datasets/gen_bev_images.py).

tests/test_bev.py checks the fast generators against it pixel for pixel; benchmarks/bev.py times them against it.
It shares no code with models/bev.py, which numbers voxels with a dense table instead of sorting:
  1. crop |x|, |y| < range_m and |z| < z_range_m (None: range_m), strict, in float64;
  2. Open3D voxel_down_sample: the grid is anchored at this scan's min_bound - voxel_m / 2, each occupied voxel
     gives the mean of its points;
  3. pixel row = c - floor(x / pixel_m), col = c - floor(y / pixel_m) of each centroid, c = range_m / pixel_m.
"""
from __future__ import annotations

import numpy as np


def _voxel_centroids(points: np.ndarray, range_m: float, voxel_m: float, z_range_m: float | None) -> np.ndarray:
    """Steps 1-2: (V, 3) float64 centroids, via np.unique over packed int64 voxel keys."""
    p = np.asarray(points)[:, :3].astype(np.float64)
    z_lim = range_m if z_range_m is None else z_range_m
    p = p[(np.abs(p[:, 0]) < range_m) & (np.abs(p[:, 1]) < range_m) & (np.abs(p[:, 2]) < z_lim)]
    if len(p) == 0:
        return np.zeros((0, 3))
    idx = np.floor((p - (p.min(axis=0) - 0.5 * voxel_m)) / voxel_m).astype(np.int64)
    dims = idx.max(axis=0) + 1
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    return np.stack([np.bincount(inverse, p[:, a]) for a in range(3)], axis=1) / count[:, None]


def reference_bev(points: np.ndarray, kind: str, range_m: float = 40., voxel_m: float = 0.4, pixel_m: float = 0.4,
                  cap: int = 10, height_clip_m: float = 20., z_range_m: float | None = None) -> np.ndarray:
    """(S, S) uint8 density (Eq. 3: min(n, cap) / max, times 255) or height image (Eq. 4-6: mean height above the
    lowest centroid over H_max = min(max pixel mean, height_clip_m)) of (M, >=3) points; rint is half-to-even."""
    if kind not in ('density', 'height'):
        raise ValueError(f'unknown BEV kind {kind!r}')
    c = round(range_m / pixel_m)
    size = 2 * c + 1
    image = np.zeros(size * size, np.uint8)
    cent = _voxel_centroids(points, range_m, voxel_m, z_range_m)
    if len(cent) == 0:
        return image.reshape(size, size)
    rows = c - np.floor(cent[:, 0] / pixel_m).astype(np.int64)
    cols = c - np.floor(cent[:, 1] / pixel_m).astype(np.int64)
    pixels, inverse, n = np.unique(rows * size + cols, return_inverse=True, return_counts=True)
    if kind == 'density':
        capped = np.minimum(n, cap)
        image[pixels] = np.rint(255.0 * capped / capped.max())
    else:
        mean = np.bincount(inverse, cent[:, 2] - cent[:, 2].min()) / n
        h_max = min(mean.max(), height_clip_m)
        if h_max > 0:  # else every centroid is at the same height: all pixels stay 0
            image[pixels] = np.rint(255.0 * np.clip(mean / h_max, 0.0, 1.0))
    return image.reshape(size, size)
