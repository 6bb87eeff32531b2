"""Speed of the BEV generators (models/bev.py, paper Sec. IV-A) against a straightforward np.unique pipeline.

The pipeline is the test reference tests/reference_bev.py, the obvious implementation of the same semantics,
so the outputs must be identical. The scans are HDL-64E-like (tests/scans.py: ring-major, ground, facades and
clutter, far returns cropped). Both pipelines run single-threaded (numpy's elementwise ops, bincount and unique
use one core).

    python -c "import benchmarks.bev as b; print(b.run(quick=True))"
"""
from __future__ import annotations

import time
from functools import partial
from typing import Callable

import numpy as np

from models.bev import density_image, height_image
from tests.reference_bev import reference_bev
from tests.scans import hdl64_like_scan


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
    pairs = {kind: (fast, partial(reference_bev, kind=kind))
             for kind, fast in (('density', density_image), ('height', height_image))}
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
