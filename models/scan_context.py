"""Scan Context (Kim & Kim, "Scan Context: Egocentric Spatial Descriptor for Place Recognition within 3D Point
Cloud Map", IROS 2018): a training-free LiDAR place descriptor, the usual reference row of place-recognition
tables. Written from the paper; settings follow the authors' code (irapkaist/scancontext, Scancontext.h).

Descriptor (rings x sectors, float32): a polar grid over the horizontal disc of radius max_range_m around the
sensor (x forward, y left, z up). Ring r holds horizontal ranges [r, r+1) * max_range_m / rings, sector s the
azimuths [s, s+1) * 360 / sectors degrees counter-clockwise from +x. A bin holds the largest point height
z + lidar_height_m (the sensor's mounting height, so the ground is near 0; heights below 0 count as 0); an
empty bin is 0. Points are voxel-downsampled first (voxel_m; 0 = off) so dense near-range returns do not
decide a bin alone.

Ring key (rings,): each ring's mean over its sectors. A yaw only permutes the sectors, so the key is rotation
invariant; the num_candidates frames with the nearest keys (L2) are the only ones compared in full (the
authors' kd-tree, NUM_CANDIDATES_FROM_TREE = 10).

Distance of descriptors a, b (in [0, 1], heights are >= 0 so cosines are too):
    d(a, b) = min_s 1 - mean_{c in E_s} cos(a[:, c], b[:, (c + s) % S]),
E_s the columns c where a[:, c] and b[:, (c + s) % S] are both non-empty (d = 1 at shift s when E_s is empty).
Shift convention: the best shift s says that b looks like a with its points rotated by +s * 360/S degrees
about z (counter-clockwise seen from above), i.e. sensor b is yawed by -s * 360/S degrees against sensor a
(mod 360). `sc_distance` is the definition, pair by pair; `pairwise_sc_distance` the same as matrix products
over the S shifts of unit-normalised columns.
"""
from __future__ import annotations

import numpy as np

from models.bev import voxel_centroids

_SCRATCH_FLOATS = 1 << 23  # floats of (chunk * S, N) similarity scratch per block: 32 MB of float32


def scan_context(points: np.ndarray, rings: int = 20, sectors: int = 60, max_range_m: float = 80.0,
                 lidar_height_m: float = 2.0, voxel_m: float = 0.5) -> np.ndarray:
    """(rings, sectors) float32 descriptor of (M, >=3) points in the sensor frame (m); NaN/inf points dropped."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f'points must have shape (M, >=3), got {pts.shape}')
    if rings < 1 or sectors < 1 or not max_range_m > 0 or voxel_m < 0:
        raise ValueError(f'need rings, sectors >= 1, max_range_m > 0, voxel_m >= 0; got {rings}, {sectors}, '
                         f'{max_range_m}, {voxel_m}')
    xyz = pts[:, :3].astype(np.float64)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if voxel_m > 0 and len(xyz):
        xyz = voxel_centroids(xyz, voxel_m)
    horiz = np.hypot(xyz[:, 0], xyz[:, 1])
    keep = horiz <= max_range_m  # the authors' code drops points beyond the radius, keeps those on it
    ring = np.minimum((horiz[keep] * (rings / max_range_m)).astype(np.intp), rings - 1)
    # azimuth in [0, 2 pi); the mod of a tiny negative angle rounds up to 2 pi, hence the clip
    azimuth = np.mod(np.arctan2(xyz[keep, 1], xyz[keep, 0]), 2 * np.pi)
    sector = np.minimum((azimuth * (sectors / (2 * np.pi))).astype(np.intp), sectors - 1)
    desc = np.zeros(rings * sectors, np.float64)
    np.maximum.at(desc, ring * sectors + sector, np.maximum(xyz[keep, 2] + lidar_height_m, 0.0))
    return desc.reshape(rings, sectors).astype(np.float32)


def ring_key(sc: np.ndarray) -> np.ndarray:
    """(..., rings, sectors) descriptors -> (..., rings) float32 rotation-invariant keys (mean over sectors)."""
    return np.asarray(sc, dtype=np.float32).mean(axis=-1)


def sc_distance(a: np.ndarray, b: np.ndarray) -> tuple[float, int]:
    """(distance in [0, 1], best column shift) of two (rings, sectors) descriptors: the module's definition,
    shift by shift in float64. Ties go to the smallest shift."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f'descriptors must share one (rings, sectors) shape, got {a.shape} and {b.shape}')
    norm_a = np.linalg.norm(a, axis=0)  # (S,)
    best, best_shift = np.inf, 0
    for s in range(a.shape[1]):
        shifted = np.roll(b, -s, axis=1)  # shifted[:, c] = b[:, (c + s) % S]
        norm_b = np.linalg.norm(shifted, axis=0)
        both = (norm_a > 0) & (norm_b > 0)
        cos = (a[:, both] * shifted[:, both]).sum(axis=0) / (norm_a[both] * norm_b[both])
        d = max(0.0, 1.0 - cos.mean()) if both.any() else 1.0
        if d < best:
            best, best_shift = d, s
    return float(best), best_shift


def _unit_columns(sc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., R, S) descriptors -> unit-norm columns (..., R, S) float32 (empty columns stay 0) and the
    (..., S) float32 mask of non-empty columns."""
    sc = np.asarray(sc, dtype=np.float32)
    norm = np.linalg.norm(sc, axis=-2, keepdims=True)  # (..., 1, S)
    unit = np.divide(sc, norm, out=np.zeros_like(sc), where=norm > 0)
    return unit, (norm[..., 0, :] > 0).astype(np.float32)


def _rolled(x: np.ndarray) -> np.ndarray:
    """(..., S) -> (..., S shifts, S): row s holds x[..., (j - s) % S] at column j, so that a row-by-column
    product pairs query column c with database column (c + s) % S."""
    s = x.shape[-1]
    return x[..., (np.arange(s)[None, :] - np.arange(s)[:, None]) % s]


def _shifted_distances(unit_q: np.ndarray, mask_q: np.ndarray, unit_db: np.ndarray,
                       mask_db: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, N) distances and best shifts from unit columns (Q, R, S), (N, R, S) and masks (Q, S), (N, S)."""
    q, rings, sectors = unit_q.shape
    n = unit_db.shape[0]
    # (Q, S shifts, R, S) -> (Q * S, R * S): one matrix product sums the column cosines of every shift
    rolled = np.moveaxis(_rolled(unit_q), -2, 1).reshape(q * sectors, rings * sectors)
    cos_sum = (rolled @ unit_db.reshape(n, rings * sectors).T).reshape(q, sectors, n)
    both = (_rolled(mask_q).reshape(q * sectors, sectors) @ mask_db.T).reshape(q, sectors, n)  # |E_s|
    # clipped: float32 sums of unit cosines can exceed the column count by a rounding error
    dist = np.clip(np.where(both > 0, 1.0 - cos_sum / np.maximum(both, 1.0), 1.0), 0.0, 1.0)
    shift = np.argmin(dist, axis=1)  # first minimum: ties go to the smallest shift, as in sc_distance
    return np.take_along_axis(dist, shift[:, None, :], axis=1)[:, 0, :], shift


def pairwise_sc_distance(queries: np.ndarray, database: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Q, N) float32 distances and (Q, N) int64 best shifts between (Q, R, S) queries and (N, R, S) database
    descriptors (sc_distance of every pair, float32 rounding aside). Blocks of queries keep the scratch near
    32 MB."""
    queries, database = np.asarray(queries), np.asarray(database)
    if queries.ndim != 3 or database.ndim != 3 or queries.shape[1:] != database.shape[1:]:
        raise ValueError(f'expected (Q, R, S) and (N, R, S) descriptors, got {queries.shape} and {database.shape}')
    unit_db, mask_db = _unit_columns(database)
    sectors, n = database.shape[2], database.shape[0]
    dist = np.empty((queries.shape[0], n), np.float32)
    shift = np.empty((queries.shape[0], n), np.int64)
    chunk = max(1, _SCRATCH_FLOATS // max(sectors * n, 1))
    for a in range(0, queries.shape[0], chunk):
        unit_q, mask_q = _unit_columns(queries[a:a + chunk])
        dist[a:a + chunk], shift[a:a + chunk] = _shifted_distances(unit_q, mask_q, unit_db, mask_db)
    return dist, shift


class ScanContextDatabase:
    """Online, append-only database of descriptors of one shape: `add` appends a frame, `query` searches the
    first `searchable` frames (an exclusion window keeps the recent ones out): the num_candidates nearest ring
    keys (L2), then the full shifted distance among them."""

    def __init__(self):
        self._n = 0
        self._keys = self._unit = self._mask = None  # (capacity, R), (capacity, R, S), (capacity, S)

    def __len__(self) -> int:
        return self._n

    def add(self, sc: np.ndarray) -> int:
        """Append one (R, S) descriptor; returns its index."""
        sc = np.asarray(sc, dtype=np.float32)
        if self._unit is None:
            if sc.ndim != 2:
                raise ValueError(f'a descriptor must have shape (rings, sectors), got {sc.shape}')
            self._keys = np.empty((16, sc.shape[0]), np.float32)
            self._unit = np.empty((16, *sc.shape), np.float32)
            self._mask = np.empty((16, sc.shape[1]), np.float32)
        if sc.shape != self._unit.shape[1:]:
            raise ValueError(f'descriptor shape {sc.shape} differs from the database {self._unit.shape[1:]}')
        if self._n == len(self._unit):  # double the capacity: amortised O(1) appends
            self._keys, self._unit, self._mask = (np.concatenate([x, np.empty_like(x)])
                                                  for x in (self._keys, self._unit, self._mask))
        self._keys[self._n] = ring_key(sc)
        self._unit[self._n], self._mask[self._n] = _unit_columns(sc)
        self._n += 1
        return self._n - 1

    def query(self, sc: np.ndarray, searchable: int, num_candidates: int = 10) -> tuple[int, float, int]:
        """Best (index, distance, shift) among indices < searchable; (-1, inf, 0) when there is none.
        Ties go to the smallest index."""
        if num_candidates < 1:
            raise ValueError(f'num_candidates must be >= 1, got {num_candidates}')
        searchable = min(int(searchable), self._n)
        if searchable <= 0:
            return -1, float('inf'), 0
        key = ring_key(sc)
        gap = np.square(self._keys[:searchable] - key).sum(axis=1)  # (searchable,) squared L2 of ring keys
        cand = np.arange(searchable) if searchable <= num_candidates else \
            np.sort(np.argpartition(gap, num_candidates - 1)[:num_candidates])
        unit_q, mask_q = _unit_columns(sc[None])
        dist, shift = _shifted_distances(unit_q, mask_q, self._unit[cand], self._mask[cand])
        best = int(np.argmin(dist[0]))
        return int(cand[best]), float(dist[0, best]), int(shift[0, best])
