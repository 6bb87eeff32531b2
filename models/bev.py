"""BEV images of a LiDAR scan: point density (paper Sec. IV-A, Eq. 3) and mean height (Eq. 4-6).

Geometry follows BEVPlace++'s generator exactly (official code zjuluolun/BEVPlace2, datasets/gen_bev_images.py;
voxels as Open3D's VoxelDownSample, isl-org/Open3D cpp/open3d/geometry/PointCloud.cpp), in this order:
  1. strict crop |x| < range_m, |y| < range_m, |z| < z_range_m (before voxelising);
  2. Open3D `voxel_down_sample` semantics: the grid is anchored per scan at min_bound - 0.5*voxel_m, a point
     goes to voxel floor((p - anchor) / voxel_m), each occupied voxel yields the mean of its points (summed
     sequentially in point order, in float64, as Open3D does);
  3. the voxel centroids are binned into pixels with floor indexing: row = c - floor(x/pixel_m),
     col = c - floor(y/pixel_m), c = range_m/pixel_m, so the image is (2c+1) x (2c+1) (201 x 201 for 40 m at
     0.4 m/px; x forward is up, y left is left; row 0 and column 0 stay empty).
Density pixel = rint(255 * min(n, cap) / max min(n, cap)) with n the number of centroids in the pixel.
Height pixel: heights are shifted so the lowest centroid is at 0 (Eq. 4), a pixel holds the mean shifted height
of its centroids divided by H_max = min(max pixel mean, height_clip_m) (Eq. 5-6), clipped to [0, 1], times 255,
rint. Both images are uint8 (rint is round-half-to-even, as the PNG writer: 25.5 -> 26, 76.5 -> 76).

Speed: no sort. Voxel keys index a dense grid over the scan's bounding box (at most 8.1 M cells for the paper
geometry) that numbers the occupied voxels, and np.bincount sums per voxel and per pixel; grids larger than
_DENSE_MAX_CELLS (tall aerial crops) number voxels with np.unique instead. Both paths give identical results.
"""
from __future__ import annotations

from typing import Callable

import numpy as np
import torch

_DENSE_MAX_CELLS = 1 << 24  # dense voxel tables up to 16.8 M cells (17 MB mask + 67 MB sparse int32)


def _checked(points: np.ndarray) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f'points must have shape (M, >=3), got {pts.shape}')
    return pts


def _columns(pts: np.ndarray, keep: np.ndarray | None = None) -> np.ndarray:
    """x, y, z of (M, >=3) points (rows where `keep`) -> (3, n) float64, each axis copied from its column."""
    cols = np.empty((3, pts.shape[0] if keep is None else int(np.count_nonzero(keep))), np.float64)
    for a in range(3):
        cols[a] = pts[:, a] if keep is None else pts[:, a][keep]
    return cols


def _crop(points: np.ndarray, range_m: float, z_range_m: float | None) -> np.ndarray:
    """Points strictly inside |x|, |y| < range_m and |z| < z_range_m (None: range_m) -> (3, n) float64."""
    pts = _checked(points)
    z_lim = range_m if z_range_m is None else z_range_m
    if not (range_m > 0 and z_lim > 0):
        raise ValueError(f'range_m and z_range_m must be > 0, got {range_m} and {z_range_m}')
    # np.float64 limits make the comparison float64 also for float32 points (a Python float would be cast to
    # float32, moving a limit such as 40.1 m); NaN and inf coordinates fail it and are dropped.
    lim, z_lim = np.float64(range_m), np.float64(z_lim)
    keep = np.abs(pts[:, 0]) < lim
    keep &= np.abs(pts[:, 1]) < lim
    keep &= np.abs(pts[:, 2]) < z_lim
    return _columns(pts, keep)


def _voxel_means(cols: np.ndarray, voxel_m: float, axes: tuple[int, ...]) -> np.ndarray:
    """Open3D voxel centroids of (3, n) float64 points -> (len(axes), V) float64, voxels in key order.

    Voxel index per axis is floor((p - anchor) / voxel_m), anchor = min_bound - 0.5*voxel_m (per scan). The
    index is non-negative, and since subtraction and division are monotonic the largest index of each axis is
    that of the axis maximum, which sizes the dense grid without a pass over the indices.
    """
    if not voxel_m > 0:
        raise ValueError(f'voxel_m must be > 0, got {voxel_m}')
    n = cols.shape[1]
    if n == 0:
        return np.empty((len(axes), 0), np.float64)
    lo = cols.min(axis=1)
    anchor = lo - 0.5 * voxel_m
    dims = np.floor((cols.max(axis=1) - anchor) / voxel_m) + 1  # (3,) cells per axis, as floats
    cells = float(np.prod(dims))
    if cells >= 2.0 ** 53:
        raise ValueError(f'voxel grid of {cells:.3g} cells is too large for voxel_m={voxel_m}')
    # key = (ix * ny + iy) * nz + iz, accumulated in float64 (exact below 2^53 cells).
    key = np.empty(n, np.float64)
    idx = np.empty(n, np.float64)
    for a in range(3):
        out = key if a == 0 else idx
        np.subtract(cols[a], anchor[a], out=out)
        out /= voxel_m
        np.floor(out, out=out)
        if a > 0:
            key *= dims[a]
            key += idx
    key = key.astype(np.intp)
    if cells <= _DENSE_MAX_CELLS:
        # Memory traffic over the dense grid is what costs: a 1-byte occupancy mask (zeroed) and an
        # uninitialised int32 cell -> voxel table of which only occupied cells are written and read.
        occupied_mask = np.zeros(int(cells), bool)
        occupied_mask[key] = True
        occupied = np.flatnonzero(occupied_mask)  # key order
        table = np.empty(int(cells), np.int32)
        table[occupied] = np.arange(occupied.size, dtype=np.int32)
        inverse = table[key].astype(np.intp)  # bincount would cast an int32 index on every call
        n_per = np.bincount(inverse, minlength=occupied.size)
    else:
        _, inverse = np.unique(key, return_inverse=True)
        n_per = np.bincount(inverse)
    # Voxel numbers follow key order; bincount adds weights in point order, i.e. Open3D's sequential sums.
    return np.stack([np.bincount(inverse, cols[a], minlength=n_per.size) / n_per for a in axes])


def voxel_centroids(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Open3D `voxel_down_sample` of (M, >=3) points (no crop) -> (V, 3) float64 voxel centroids.

    The grid is anchored at this scan's min_bound - 0.5*voxel_m; voxels come out in (ix, iy, iz) key order.
    """
    cols = _columns(_checked(points))
    if not np.isfinite(cols).all():
        raise ValueError('points must be finite')
    return _voxel_means(cols, voxel_m, (0, 1, 2)).T


def _half_width(range_m: float, pixel_m: float) -> int:
    """c = range_m / pixel_m, which must be a whole number of pixels (the image is (2c+1) x (2c+1))."""
    if not pixel_m > 0:
        raise ValueError(f'pixel_m must be > 0, got {pixel_m}')
    ratio = range_m / pixel_m
    c = int(round(ratio))
    if c < 1 or abs(ratio - c) > 1e-9 * c:
        raise ValueError(f'range_m / pixel_m must be a positive integer, got {range_m} / {pixel_m} = {ratio}')
    return c


def _pixel_index(x: np.ndarray, y: np.ndarray, c: int, pixel_m: float) -> np.ndarray:
    """Flat pixel index row * S + col of centroids, row = c - floor(x/pixel_m), col = c - floor(y/pixel_m).

    |x|, |y| < range_m keeps floor(./pixel_m) in [-c, c]; the clip only guards a range_m/pixel_m that is an
    integer up to rounding, where a point within an ulp of the crop edge could round onto c + 1 or -c - 1.
    """
    size = 2 * c + 1
    fx = np.floor(x / pixel_m)
    fy = np.floor(y / pixel_m)
    np.clip(fx, -c, c, out=fx)
    np.clip(fy, -c, c, out=fy)
    fx *= -size
    fx -= fy
    fx += c * size + c
    return fx.astype(np.intp)


def density_image(points: np.ndarray, range_m: float = 40., voxel_m: float = 0.4, pixel_m: float = 0.4,
                  cap: int = 10, z_range_m: float | None = None) -> np.ndarray:
    """BEV density image (Eq. 3) of (M, >=3) sensor-frame points in metres -> (S, S) uint8, S = 2*range/pixel+1."""
    if cap < 1:
        raise ValueError(f'cap must be >= 1, got {cap}')
    c = _half_width(range_m, pixel_m)
    size = 2 * c + 1
    x, y = _voxel_means(_crop(points, range_m, z_range_m), voxel_m, (0, 1))
    count = np.bincount(_pixel_index(x, y, c, pixel_m), minlength=size * size)
    np.minimum(count, cap, out=count)
    top = int(count.max())
    if top == 0:
        return np.zeros((size, size), np.uint8)
    # Pixel value per capped count 0..top. 255 * n is exact, so the division rounds once and rint sees the
    # true ratio (25.5 -> 26, 76.5 -> 76).
    value = np.rint(255.0 * np.arange(top + 1) / top).astype(np.uint8)
    return value[count].reshape(size, size)


def height_image(points: np.ndarray, range_m: float = 40., voxel_m: float = 0.4, pixel_m: float = 0.4,
                 height_clip_m: float = 20., z_range_m: float | None = None) -> np.ndarray:
    """BEV height image (Eq. 4-6) of (M, >=3) sensor-frame points in metres -> (S, S) uint8; empty pixels 0."""
    if not height_clip_m > 0:
        raise ValueError(f'height_clip_m must be > 0, got {height_clip_m}')
    c = _half_width(range_m, pixel_m)
    size = 2 * c + 1
    x, y, z = _voxel_means(_crop(points, range_m, z_range_m), voxel_m, (0, 1, 2))
    if z.size == 0:
        return np.zeros((size, size), np.uint8)
    pix = _pixel_index(x, y, c, pixel_m)
    count = np.bincount(pix, minlength=size * size)
    total = np.bincount(pix, z - z.min(), minlength=size * size)  # Eq. 4: lowest centroid at height 0
    occupied = count > 0
    mean = np.zeros(size * size, np.float64)
    mean[occupied] = total[occupied] / count[occupied]  # Eq. 5, metres
    h_max = min(float(mean.max()), height_clip_m)  # Eq. 6
    if h_max <= 0:  # every centroid at the same height: all pixels are 0
        return np.zeros((size, size), np.uint8)
    value = np.clip(mean / h_max, 0.0, 1.0)
    return np.rint(255.0 * value).astype(np.uint8).reshape(size, size)


BEV_KINDS: dict[str, Callable[..., np.ndarray]] = {'density': density_image, 'height': height_image}


def bev_image(points: np.ndarray, kind: str = 'density', **geometry) -> np.ndarray:
    """`density_image` or `height_image` of `points` by name; `geometry` holds that function's keywords."""
    if kind not in BEV_KINDS:
        raise ValueError(f'unknown BEV kind {kind!r}; valid: {sorted(BEV_KINDS)}')
    return BEV_KINDS[kind](points, **geometry)


def to_network_input(images: np.ndarray | torch.Tensor) -> torch.Tensor:
    """(B, H, W) uint8 BEV images -> (B, 3, H, W) float32 network input: value / 256, repeated to 3 channels.

    The official BEVPlace++ code (zjuluolun/BEVPlace2) divides by 256 (not 255) and applies no ImageNet mean/std.
    A tensor input keeps its device.
    """
    if isinstance(images, np.ndarray):
        # memory-mapped caches are read-only; torch needs a writable buffer (one small copy per batch)
        images = np.ascontiguousarray(images) if images.flags.writeable else np.array(images)
    x = torch.from_numpy(images) if isinstance(images, np.ndarray) else images
    if x.dtype != torch.uint8 or x.ndim != 3:
        raise ValueError(f'images must be (B, H, W) uint8, got {tuple(x.shape)} {x.dtype}')
    return (x.to(torch.float32) / 256.0).unsqueeze(1).repeat(1, 3, 1, 1)
