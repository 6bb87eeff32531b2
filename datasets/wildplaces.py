"""Wild-Places (handheld VLP-16 in the Venman and Karawatha forests, Brisbane) as a LidarSequence.

Step 5 of the OCLPlace protocol (paper §IV-A, Table I): train on Venman V-01, test on V-04 and Karawatha K-04
(14 months apart). Format facts are from the csiro-robotics/Wild-Places README and scripts.

Layout, v3.0 (Nov 2025) or v1.0/v2.0 (the sequence folder inside its forest folder)::

    <root>/V-01/Clouds_downsampled/<time>.bin            v3: float32 x, y, z, intensity (16-byte records)
    <root>/Venman/V-01/Clouds_downsampled/<time>.pcd     v1/v2 (K-0X under <root>/Karawatha/); needs pypcd4
    <sequence folder>/poses_aligned.csv                  poses, preferred when present
    <sequence folder>/submap_poses.csv                   (v3 training scripts), used otherwise

The CSV has a header naming a time column (`%time` in v3 training files, `timestamp` elsewhere) and x, y, z, qx,
qy, qz, qw (m, scalar-last quaternion; x = easting, y = northing). A cloud matches the CSV row whose time string
equals its file stem exactly (1:1, no nearest search); `times` are those strings read as seconds.

A cloud is a pre-aggregated, downsampled submap, not a single sweep, so it must not be aggregated further.
Its points are returned as stored, in the submap's local frame (world <- local is the CSV pose). Wild-Places'
README does not say so; CS-Wild-Places' post-processing of these submaps (csiro-robotics, Griffiths et al.)
crops each one to a 30 m radius around its origin before anything else and calls the CSV pose local -> map,
which only makes sense for local points. A cloud whose every point lies over FAR_M from the origin
horizontally (UTM coordinates, or a map frame away from its origin: a local submap's nearest point is metres
away) is refused when read rather than turned into an empty BEV.

Skip policy (counts in `.skipped`, written to the BEV cache's meta.json):
    'nonfinite_gt_rows'   CSV rows with a NaN/inf value are dropped;
    'no_pose'             clouds whose stem has no CSV row are dropped;
    'pose_without_cloud'  CSV rows without a cloud (counted only);
    'empty'               zero-byte .bin clouds are skipped;
    points with a NaN/inf value are dropped when read (per scan in `.dropped_nonfinite`).
Errors (DatasetError naming the file): missing folders or CSV, a CSV without a time column or pose column, a
malformed or non-increasing CSV line (e.g. a repeated time), a .bin size that is not a multiple of 16 bytes,
no cloud matching any CSV time, .pcd clouds without pypcd4 installed, a cloud that is not in its local frame.
"""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from datasets.base import DatasetError
from datasets.poses import clean_rows, not_a_file, quaternion_poses, read_records, read_table, shift_origin

log = logging.getLogger(__name__)

RECORD = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4')])
FORESTS = {'V': 'Venman', 'K': 'Karawatha'}
POSE_FILES = ('poses_aligned.csv', 'submap_poses.csv')
TIME_COLUMNS = ('%time', 'timestamp')
POSE_COLUMNS = ('x', 'y', 'z', 'qx', 'qy', 'qz', 'qw')
FAR_M = 150.0  # m: a local submap has points near its origin, the VLP-16 reaches 100 m (module docstring)
PYPCD4_HINT = "pip install pypcd4 (needed for Wild-Places v1/v2 .pcd submaps)"


class WildPlacesSequence:
    """One Wild-Places sequence: downsampled submaps with the CSV pose of the same time string.

    root: dataset folder (v3 or v1/v2 layout, module docstring); sequence: e.g. 'V-01' or 'K-04'; poses_file:
    CSV name inside the sequence folder (default: the first of POSE_FILES that exists); origin_m: optional (3,)
    world origin in metres subtracted from every position.
    """

    version = 1  # bump when what the loader returns (points, poses, times, skips) changes: cache keys hold it

    def __init__(self, root: str | Path, sequence: str, *, poses_file: str | None = None,
                 origin_m: np.ndarray | None = None):
        root = Path(root)
        self.name = f"wildplaces/{sequence}"
        self.skipped: Counter = Counter()
        self.dropped_nonfinite: dict[int, int] = {}  # scan index -> non-finite points dropped at last read
        candidates = [root / sequence] + ([root / FORESTS[sequence[0]] / sequence] if sequence[:1] in FORESTS else [])
        folder = next((c for c in candidates if c.is_dir()), None)
        if folder is None:
            raise DatasetError(f"{candidates[0]}: sequence folder not found (looked for "
                               f"{', '.join(map(str, candidates))})")
        clouds = _cloud_files(folder / 'Clouds_downsampled')
        csv_path = folder / poses_file if poses_file else next(
            (folder / name for name in POSE_FILES if (folder / name).is_file()), folder / POSE_FILES[0])
        csv_strings, csv_times, values, self.skipped['nonfinite_gt_rows'] = _read_pose_csv(csv_path)
        stems = np.array([p.stem for p in clouds])
        _, cloud_idx, row_idx = np.intersect1d(stems, csv_strings, assume_unique=True, return_indices=True)
        self.skipped['no_pose'] = len(clouds) - len(cloud_idx)
        self.skipped['pose_without_cloud'] = len(csv_strings) - len(row_idx)
        order = np.argsort(csv_times[row_idx], kind='stable')
        cloud_idx, row_idx = cloud_idx[order], row_idx[order]
        paths = [clouds[k] for k in cloud_idx]
        if clouds[0].suffix == '.bin':
            nonempty = _nonempty_bins(paths)
            self.skipped['empty'] = int((~nonempty).sum())
            paths, row_idx = [p for p, n in zip(paths, nonempty) if n], row_idx[nonempty]
        if not paths:
            raise DatasetError(f"{folder / 'Clouds_downsampled'}: no cloud matches a time in {csv_path}")
        self._paths = paths
        self.times = csv_times[row_idx]
        self.poses = shift_origin(quaternion_poses(values[row_idx, :3], values[row_idx, 3:7]), origin_m)
        log.info("%s: %d submaps, skipped %s", self.name, len(self), dict(self.skipped))

    def __len__(self) -> int:
        return len(self._paths)

    def points(self, i: int) -> np.ndarray:
        """(M, 3 or 4) float32 x, y, z (m, submap frame)[, intensity]; non-finite points dropped."""
        path = self._paths[i]
        if path.suffix == '.bin':
            rec = read_records(path, RECORD)
            pts = np.column_stack([rec['x'], rec['y'], rec['z'], rec['intensity']])
        else:
            pts = _read_pcd(path)
        finite = np.isfinite(pts).all(axis=1)
        self.dropped_nonfinite[i] = int((~finite).sum())
        pts = pts[finite]
        if len(pts) and np.einsum('ij,ij->i', pts[:, :2], pts[:, :2]).min() > FAR_M ** 2:
            raise DatasetError(f"{path}: every point lies over {FAR_M:.0f} m from the origin horizontally (nearest "
                               f"{np.sqrt(np.einsum('ij,ij->i', pts[:, :2], pts[:, :2]).min()):.0f} m): "
                               "not a submap in its local frame, which the loader expects")
        return pts


def _cloud_files(folder: Path) -> list[Path]:
    """The .bin clouds of `folder` (v3), else its .pcd clouds (v1/v2, checking that pypcd4 is importable)."""
    if not folder.is_dir():
        raise DatasetError(f"{folder}: folder not found")
    clouds = sorted(folder.glob('*.bin')) or sorted(folder.glob('*.pcd'))
    if not clouds:
        raise DatasetError(f"{folder}: no .bin or .pcd clouds")
    not_file = next((p for p in clouds if not p.is_file()), None)
    if not_file is not None:
        raise DatasetError(f"{not_file}: {not_a_file(not_file)}")
    if clouds[0].suffix == '.pcd':
        _pypcd4()
    return clouds


def _nonempty_bins(paths: list[Path]) -> np.ndarray:
    """(S,) bool: which .bin clouds hold points; a size that is not a multiple of the record raises."""
    sizes = np.array([p.stat().st_size for p in paths], dtype=np.int64)
    truncated = np.flatnonzero(sizes % RECORD.itemsize)
    if len(truncated):
        k = truncated[0]
        raise DatasetError(f"{paths[k]}: {sizes[k]} bytes is not a multiple of the {RECORD.itemsize}-byte record")
    return sizes > 0


def _read_pose_csv(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Kept rows of a pose CSV: time strings (K,), times (K,) s, poses (K, 7) x y z qx qy qz qw, and the number
    of dropped non-finite rows."""
    if not path.is_file():
        raise DatasetError(f"{path}: pose file not found")
    with path.open(errors='replace') as f:
        header = [name.strip() for name in f.readline().split(',')]
    time_col = next((header.index(name) for name in TIME_COLUMNS if name in header), None)
    missing = [name for name in POSE_COLUMNS if name not in header]
    if time_col is None or missing:
        raise DatasetError(f"{path}: line 1: header {','.join(header)!r} lacks "
                           f"{' or '.join(TIME_COLUMNS) if time_col is None else ', '.join(missing)}")
    table = read_table(path, len(header), delimiter=',', skiprows=1,
                       usecols=(time_col, *(header.index(name) for name in POSE_COLUMNS)))
    strings = np.char.strip(np.loadtxt(path, delimiter=',', skiprows=1, usecols=(time_col,), dtype=str, ndmin=1))
    rows = clean_rows(path, table[:, 0], table[:, 1:], skiprows=1, quat_cols=slice(3, 7))
    return strings[rows], table[rows, 0], table[rows, 1:], len(table) - len(rows)


def _pypcd4() -> Any:
    try:
        import pypcd4
    except ImportError:
        raise DatasetError(PYPCD4_HINT) from None
    return pypcd4


def _read_pcd(path: Path) -> np.ndarray:
    """(M, 3 or 4) float32 x, y, z[, intensity] of a .pcd file."""
    pypcd4 = _pypcd4()
    try:
        cloud = pypcd4.PointCloud.from_path(path)
    except (ValueError, KeyError, IndexError, TypeError, OSError) as err:
        raise DatasetError(f"{path}: unreadable .pcd: {err}") from None
    fields = [name for name in ('x', 'y', 'z', 'intensity') if name in cloud.fields]
    if fields[:3] != ['x', 'y', 'z']:
        raise DatasetError(f"{path}: .pcd has no x/y/z fields (fields: {', '.join(cloud.fields)})")
    return cloud.numpy(fields).astype(np.float32)
