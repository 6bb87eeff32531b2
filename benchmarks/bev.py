"""Speed of the BEV generators (models/bev.py, paper Sec. IV-A) against a straightforward np.unique pipeline.

The scans are HDL-64E-like (tests/scans.py: ring-major, ground, facades and clutter, far returns cropped).
Both pipelines run single-threaded (numpy's elementwise ops, bincount and unique use one core); the
reference is the obvious implementation of the same semantics, so the outputs must be identical.

    python -c "import benchmarks.bev as b; print(b.run(quick=True))"
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np

from models.bev import density_image, height_image
from tests.scans import hdl64_like_scan


def _unique_centroids(points: np.ndarray, range_m: float, voxel_m: float) -> np.ndarray:
    """Reference crop + Open3D voxel centroids with np.unique over packed int64 keys -> (V, 3) float64."""
    p = points[:, :3].astype(np.float64)
    p = p[(np.abs(p) < range_m).all(axis=1)]
    idx = np.floor((p - (p.min(axis=0) - 0.5 * voxel_m)) / voxel_m).astype(np.int64)
    dims = idx.max(axis=0) + 1
    key = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    return np.stack([np.bincount(inverse, p[:, a]) for a in range(3)], axis=1) / count[:, None]


def _unique_pixels(cent: np.ndarray, range_m: float, pixel_m: float) -> tuple[np.ndarray, int]:
    c = int(round(range_m / pixel_m))
    size = 2 * c + 1
    rows = c - np.floor(cent[:, 0] / pixel_m).astype(np.int64)
    cols = c - np.floor(cent[:, 1] / pixel_m).astype(np.int64)
    return rows * size + cols, size


def reference_density(points: np.ndarray, range_m: float = 40., voxel_m: float = 0.4, pixel_m: float = 0.4,
                      cap: int = 10) -> np.ndarray:
    pix, size = _unique_pixels(_unique_centroids(points, range_m, voxel_m), range_m, pixel_m)
    pixels, n = np.unique(pix, return_counts=True)
    n = np.minimum(n, cap)
    img = np.zeros(size * size, np.uint8)
    img[pixels] = np.rint(255.0 * n / n.max())
    return img.reshape(size, size)


def reference_height(points: np.ndarray, range_m: float = 40., voxel_m: float = 0.4, pixel_m: float = 0.4,
                     height_clip_m: float = 20.) -> np.ndarray:
    cent = _unique_centroids(points, range_m, voxel_m)
    pix, size = _unique_pixels(cent, range_m, pixel_m)
    pixels, inverse, n = np.unique(pix, return_inverse=True, return_counts=True)
    mean = np.bincount(inverse, cent[:, 2] - cent[:, 2].min()) / n
    img = np.zeros(size * size, np.uint8)
    img[pixels] = np.rint(255.0 * np.clip(mean / min(mean.max(), height_clip_m), 0.0, 1.0))
    return img.reshape(size, size)


def _time_ms(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median, best) wall time in ms of fn(); best is the cost without interference on a shared machine."""
    fn()  # warm-up: first-touch page faults and lazy imports
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return round(1e3 * float(np.median(times)), 3), round(1e3 * min(times), 3)


def run(quick: bool = False) -> dict:
    """ms per scan (median and best) of fast vs reference density/height images at 120 000 points, scaling
    over scan size, the worst-case voxel grid, and whether every output is identical to the reference."""
    repeats = 5 if quick else 30
    rng = np.random.default_rng(0)
    scans = {n: hdl64_like_scan(n, rng) for n in (30_000, 60_000, 120_000, 240_000)}
    pairs = {'density': (density_image, reference_density), 'height': (height_image, reference_height)}
    scan = scans[120_000]
    # Worst case of the dense voxel grid: two returns at z = +-39.9 m make it span the whole 80 m crop height.
    tall = scan.copy()
    tall[:2, :3] = [[0.0, 0.0, 39.9], [0.0, 0.0, -39.9]]
    identical = all(np.array_equal(fast(s), ref(s)) for s in [*scans.values(), tall] for fast, ref in pairs.values())
    scaling = []
    for n, s in scans.items():
        row = {'points': n}
        for kind, (fast, ref) in pairs.items():
            row[f'{kind}_fast_ms'], row[f'{kind}_fast_best_ms'] = _time_ms(lambda: fast(s), repeats)
            row[f'{kind}_reference_ms'], row[f'{kind}_reference_best_ms'] = _time_ms(lambda: ref(s), repeats)
        scaling.append(row)
    main = next(r for r in scaling if r['points'] == 120_000)
    kept = scan[(np.abs(scan[:, :3]) < 40.0).all(axis=1), :3].astype(np.float64)
    tall_ms, tall_best_ms = _time_ms(lambda: density_image(tall), repeats)
    return {
        'scan_points': 120_000,
        'kept_points': len(kept),
        'voxel_grid_cells': int(np.prod(np.floor((np.ptp(kept, axis=0) + 0.2) / 0.4) + 1)),
        'target_density_ms': 5.0,
        **{k: main[f'{kind}_{v}'] for kind in pairs for k, v in
           ((f'{kind}_ms', 'fast_ms'), (f'{kind}_best_ms', 'fast_best_ms'),
            (f'{kind}_reference_ms', 'reference_ms'))},
        **{f'{kind}_speedup': round(main[f'{kind}_reference_ms'] / main[f'{kind}_fast_ms'], 2) for kind in pairs},
        'density_full_height_grid_ms': tall_ms,
        'density_full_height_grid_best_ms': tall_best_ms,
        'identical_to_reference': bool(identical),
        'repeats': repeats,
        'scaling': scaling,
    }
