"""BEV cache: each sequence is converted once into BEV images, positions and timestamps.

A cache entry is a folder `<cache_dir>/bev/<name>-<key>/` with `images.npy` (N, S, S) uint8 (memory-mapped
when read, so long sequences cost no RAM), `positions.npy` (N, 3) float64 m, `times.npy` (N,) float64 s and
`meta.json`. The key hashes the source (loader and its version, path, sequence) and every setting that
changes the images (BEV kind and geometry, aggregation, subsampling), so changing one rebuilds the cache; a
half-built entry never exists because the folder is written under a temporary name (its files on disk,
fsync) and renamed, and concurrent runs build an entry once (`utils.locks.build_once`), each build first
removing what a killed build of the same entry left. An entry missing a file (one from before
source_index.npy) is built again; one whose files do not load (a disk error, a crash of the machine) is a
DatasetError naming its folder.

Frame policy: frames are kept causally when the platform moved >= subsample_m since the last kept frame
(0 keeps all). Scans that are empty after cropping are skipped ('empty_bev').

Skips: meta.json counts every skip per reason: `skipped` holds the scans the loader dropped (its `.skipped`
counter: 'empty', 'outside_gt', 'duplicate_stamp', 'no_pose', ...) plus 'empty_bev', over `source_scans`
scans in all; `skipped_rows` the ground-truth rows it dropped (`datasets.base.ROW_REASONS`); and
`nonfinite_points` of `points_read` the points with a NaN/inf coordinate dropped from the scans read, and
`filtered_points` those a loader's own filter dropped (`.dropped_filtered`: MARS-LVIG's line and blind range).
Every use of an entry prints this on one line. A sequence that loses more than `max_skip_share` of its scans,
or of the points read, is an error (a ground truth covering half the recording is a broken download, not a smaller dataset).

Scan Context (the training-free reference row): `load_or_build_scan_context` caches the descriptors of the
frames a BEV entry kept in one file `<cache_dir>/scan_context/<name>-<key>.npy`, (N, rings, sectors) float32.
"""
from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from datasets.base import ROW_REASONS, DatasetError, LidarSequence, aggregate
from models.bev import bev_image
from models.scan_context import scan_context
from utils.config import config_hash
from utils.io import atomic_save_npy, atomic_write_text, fsync_folder
from utils.locks import build_once

CACHE_VERSION = 1  # bump when the BEV code changes its output
ENTRY_FILES = ('images.npy', 'positions.npy', 'times.npy', 'source_index.npy', 'meta.json')
MAX_SKIP_SHARE = 0.2  # largest share of a sequence's scans (or of its points read) that may be skipped


@dataclass
class BevSequence:
    name: str
    images: np.ndarray     # (N, S, S) uint8 BEV images
    positions: np.ndarray  # (N, 3) float64 sensor positions, m, in the sequence's world frame
    times: np.ndarray      # (N,) float64 timestamps, s
    source_index: np.ndarray | None = None  # (N,) int64 scan of the raw sequence behind each frame

    def __len__(self) -> int:
        return len(self.times)


def subsample_by_distance(positions: np.ndarray, min_dist_m: float) -> np.ndarray:
    """Indices of frames kept when each is >= min_dist_m from the previously kept one (causal)."""
    if min_dist_m <= 0 or len(positions) == 0:
        return np.arange(len(positions))
    keep, last = [0], positions[0]
    for i in range(1, len(positions)):
        if np.linalg.norm(positions[i] - last) >= min_dist_m:
            keep.append(i)
            last = positions[i]
    return np.asarray(keep)


def frame_points(seq: LidarSequence, i: int, aggregate_n: int) -> np.ndarray:
    """(M, 3) points of frame i: scan i alone, or the latest aggregate_n scans in its sensor frame (aggregate)."""
    return aggregate(seq, i, aggregate_n) if aggregate_n > 1 else seq.points(i)[:, :3]


class _CountingReads:
    """`seq` seen through `aggregate`: remembers how many points each scan returned."""

    def __init__(self, seq: LidarSequence):
        self.seq, self.poses, self.returned = seq, seq.poses, {}

    def points(self, i: int) -> np.ndarray:
        pts = self.seq.points(i)
        self.returned[i] = len(pts)
        return pts


def skip_summary(seq: LidarSequence, empty_bev: int = 0, points: dict | None = None) -> dict:
    """Every skip of `seq` per reason (the meta.json fields of the module docstring).

    empty_bev: frames whose BEV image was empty; points: scan index -> points returned by seq.points.
    """
    counts = {k: int(v) for k, v in getattr(seq, 'skipped', {}).items()}
    scans = {k: v for k, v in counts.items() if k not in ROW_REASONS and v}
    if empty_bev:
        scans['empty_bev'] = empty_bev
    dropped = getattr(seq, 'dropped_nonfinite', {})  # scan index -> non-finite points dropped at its last read
    filtered = getattr(seq, 'dropped_filtered', {})  # scan index -> points the loader's filter dropped, same
    points = points or {}
    nonfinite = sum(dropped.get(i, 0) for i in points)
    kept_out = sum(filtered.get(i, 0) for i in points)
    return {'source_scans': len(seq) + sum(v for k, v in scans.items() if k != 'empty_bev'),
            'skipped': scans, 'skipped_rows': {k: v for k, v in counts.items() if k in ROW_REASONS and v},
            'nonfinite_points': int(nonfinite), 'filtered_points': int(kept_out),
            'points_read': int(sum(points.values()) + nonfinite + kept_out)}


def _reasons(counts: dict) -> str:
    return ', '.join(f'{k} {v}' for k, v in counts.items())


def describe(name: str, frames: int, summary: dict) -> str:
    """One line, e.g. 'BEV nclt/x: 3 frames of 6 scans; skipped 3 scans (outside_gt 3), nonfinite_gt_rows 1 rows'."""
    skipped = sum(summary['skipped'].values())
    text = f'BEV {name}: {frames} frames of {summary["source_scans"]} scans; skipped {skipped} scans'
    text += f' ({_reasons(summary["skipped"])})' if skipped else ''
    if summary['skipped_rows']:
        text += f', ground-truth rows {_reasons(summary["skipped_rows"])}'
    if summary['nonfinite_points']:
        text += f', {summary["nonfinite_points"]} of {summary["points_read"]} points non-finite'
    if summary.get('filtered_points'):  # meta.json files written before the count have none
        text += f', {summary["filtered_points"]} of {summary["points_read"]} points dropped by the loader\'s filter'
    return text


def check_skips(name: str, summary: dict, max_share: float) -> None:
    """DatasetError when more than `max_share` of the scans, or of the points read, were skipped."""
    skipped, total = sum(summary['skipped'].values()), summary['source_scans']
    if total and skipped / total > max_share:
        raise DatasetError(f'{name}: skipped {skipped} of {total} scans ({_reasons(summary["skipped"])}), '
                           f'{100 * skipped / total:.0f} % > the {100 * max_share:.0f} % allowed (max_skip_share); '
                           f'check the data and its ground truth')
    bad, read = summary['nonfinite_points'], summary['points_read']
    if read and bad / read > max_share:
        raise DatasetError(f'{name}: {bad} of {read} points read are non-finite, {100 * bad / read:.0f} % > the '
                           f'{100 * max_share:.0f} % allowed (max_skip_share)')


def load_or_build(seq: LidarSequence, source: dict, bev: dict, cache_dir: Path,
                  progress: bool = True, max_skip_share: float = MAX_SKIP_SHARE) -> BevSequence:
    """BEV images of `seq`, from the cache when it holds an entry for exactly these settings.

    source: identity of the raw data (loader and its version, path, sequence), used in the key only.
    bev: kind ('density'|'height'), range_m, z_range_m, voxel_m, pixel_m, density_cap, height_clip_m,
         aggregate (latest n scans merged into each frame), subsample_m.
    max_skip_share: the largest share of skipped scans or non-finite points a build accepts (module docstring).
    """
    settings = {'source': source, 'bev': bev, 'version': CACHE_VERSION}
    entry = Path(cache_dir) / 'bev' / _entry_name(seq.name, settings)
    build_once(Path(cache_dir) / 'locks' / f'bev-{entry.name}.lock',  # bev/ holds entries only
               lambda: all((entry / f).is_file() for f in ENTRY_FILES),  # an older entry's missing file: rebuilt
               lambda: _build(seq, settings, bev, entry, progress, max_skip_share))
    try:
        meta = json.loads((entry / 'meta.json').read_text())
        frames = BevSequence(name=seq.name, images=np.load(entry / 'images.npy', mmap_mode='r'),
                             positions=np.load(entry / 'positions.npy'), times=np.load(entry / 'times.npy'),
                             source_index=np.load(entry / 'source_index.npy'))
        if not len(frames.images) == len(frames.positions) == len(frames.times) == len(frames.source_index) \
                == meta['frames']:
            raise ValueError(f'{meta["frames"]} frames in meta.json, arrays of other lengths')
    except (OSError, ValueError, EOFError, KeyError) as e:  # a disk error or a crash of the machine
        raise DatasetError(f'{entry}: damaged BEV cache entry ({type(e).__name__}: {e}); delete the folder and '
                           'the next run rebuilds it') from None
    if 'skipped' in meta:  # entries built before skips were counted lack it
        print(describe(seq.name, meta['frames'], meta), flush=True)  # on every use, built now or before
        check_skips(seq.name, meta, max_skip_share)  # an entry built under a looser max_skip_share too
    return frames


def _entry_name(seq_name: str, settings: dict) -> str:
    """File-system-safe cache entry name: the sequence name (last 60 characters) and a hash of `settings`."""
    safe = ''.join(c if c.isalnum() or c in '-_' else '_' for c in seq_name)[-60:]
    return f'{safe}-{config_hash(settings, 12)}'


def _build(seq: LidarSequence, settings: dict, bev: dict, entry: Path, progress: bool, max_skip_share: float) -> None:
    check_skips(seq.name, skip_summary(seq), max_skip_share)  # the loader's skips fail before any image is made
    geometry = {k: bev[k] for k in ('range_m', 'z_range_m', 'voxel_m', 'pixel_m')}
    extra = {'cap': bev['density_cap']} if bev['kind'] == 'density' else {'height_clip_m': bev['height_clip_m']}
    keep = subsample_by_distance(seq.poses[:, :3, 3], bev['subsample_m'])
    reads = _CountingReads(seq)
    images, kept, empty = [], [], 0
    for i in tqdm(keep, desc=f'BEV {seq.name}', unit='scan', disable=not progress, leave=False):
        img = bev_image(frame_points(reads, int(i), bev['aggregate']), kind=bev['kind'], **geometry, **extra)
        if not img.any():
            empty += 1
            continue
        images.append(img)
        kept.append(i)
    kept = np.asarray(kept, dtype=np.int64)
    summary = skip_summary(seq, empty, reads.returned)
    check_skips(seq.name, summary, max_skip_share)
    entry.parent.mkdir(parents=True, exist_ok=True)
    for stale in entry.parent.glob(f'.tmp-{entry.name}-*'):  # left by a killed build of this entry (we hold its lock)
        shutil.rmtree(stale, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(dir=entry.parent, prefix=f'.tmp-{entry.name}-'))
    try:  # each file on disk (fsync) before the folder is renamed into place: a crash leaves no empty file
        atomic_save_npy(tmp / 'images.npy', np.stack(images) if images else np.zeros((0, 1, 1), np.uint8))
        atomic_save_npy(tmp / 'positions.npy', seq.poses[kept, :3, 3].astype(np.float64))
        atomic_save_npy(tmp / 'times.npy', np.asarray(seq.times, dtype=np.float64)[kept])
        atomic_save_npy(tmp / 'source_index.npy', kept)
        meta = {'name': seq.name, 'settings': settings, 'frames': int(len(kept)),
                'scans': int(len(seq)), 'skipped_empty': empty, **summary}
        atomic_write_text(tmp / 'meta.json', json.dumps(meta, indent=2, default=str))
        if entry.exists():
            shutil.rmtree(entry)
        tmp.rename(entry)
        fsync_folder(entry.parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ==== Scan Context descriptors (the training-free reference row) ====

SCAN_CONTEXT_VERSION = 1  # bump when models/scan_context.py changes its output


@dataclass
class ScanContextSequence:
    name: str
    descriptors: np.ndarray  # (N, rings, sectors) float32 Scan Context of each frame
    positions: np.ndarray    # (N, 3) float64 sensor positions, m
    times: np.ndarray        # (N,) float64 timestamps, s


def load_or_build_scan_context(seq: LidarSequence, frames: BevSequence, source: dict, settings: dict,
                               aggregate_n: int, cache_dir: Path, progress: bool = True) -> ScanContextSequence:
    """Scan Context of the frames of `seq` that its BEV cache entry `frames` kept (so the network and Scan
    Context are scored on the same frames), from `<cache_dir>/scan_context/<name>-<key>.npy` when present.

    settings: models.scan_context.scan_context keywords; aggregate_n: latest scans merged into each frame, as
    for the BEV. The key hashes the source, the kept scans, aggregate_n and settings; the file is written
    atomically and concurrent runs build it once.
    """
    key = {'source': source, 'scans': config_hash({'index': frames.source_index.tolist()}, 12),
           'aggregate': aggregate_n, 'scan_context': settings, 'version': SCAN_CONTEXT_VERSION}
    path = Path(cache_dir) / 'scan_context' / f'{_entry_name(seq.name, key)}.npy'

    def build() -> None:
        desc = np.zeros((len(frames), settings['rings'], settings['sectors']), np.float32)
        for k, i in enumerate(tqdm(frames.source_index, desc=f'Scan Context {seq.name}', unit='scan',
                                   disable=not progress, leave=False)):
            desc[k] = scan_context(frame_points(seq, int(i), aggregate_n), **settings)
        for stale in path.parent.glob(f'.{path.name}.*.tmp'):  # a killed build's of this file (we hold its lock)
            stale.unlink(missing_ok=True)
        atomic_save_npy(path, desc)

    build_once(Path(cache_dir) / 'locks' / f'scan_context-{path.stem}.lock', path.is_file, build)
    try:
        descriptors = np.load(path)
    except (OSError, ValueError, EOFError) as e:
        raise DatasetError(f'{path}: damaged Scan Context cache file ({type(e).__name__}: {e}); delete it and the '
                           'next run rebuilds it') from None
    return ScanContextSequence(name=seq.name, descriptors=descriptors, positions=frames.positions,
                               times=frames.times)
