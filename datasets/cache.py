"""BEV cache: each sequence is converted once into BEV images, positions and timestamps.

A cache entry is a folder `<cache_dir>/bev/<name>-<key>/` with `images.npy` (N, S, S) uint8 (memory-mapped
when read, so long sequences cost no RAM), `positions.npy` (N, 3) float64 m, `times.npy` (N,) float64 s and
`meta.json`. The key hashes the source (loader, path, sequence) and every setting that changes the images
(BEV kind and geometry, aggregation, subsampling), so changing one rebuilds the cache; a half-built entry
never exists because the folder is written under a temporary name and renamed, and concurrent runs build an
entry once (`utils.locks.build_once`).

Frame policy: frames are kept causally when the platform moved >= subsample_m since the last kept frame
(0 keeps all). Scans that are empty after cropping are skipped and counted in meta.json (`skipped_empty`).
"""
from __future__ import annotations

import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from datasets.base import LidarSequence, aggregate
from models.bev import bev_image
from utils.config import config_hash
from utils.locks import build_once

CACHE_VERSION = 1  # bump when the BEV code changes its output


@dataclass
class BevSequence:
    name: str
    images: np.ndarray     # (N, S, S) uint8 BEV images
    positions: np.ndarray  # (N, 3) float64 sensor positions, m, in the sequence's world frame
    times: np.ndarray      # (N,) float64 timestamps, s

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


def load_or_build(seq: LidarSequence, source: dict, bev: dict, cache_dir: Path,
                  progress: bool = True) -> BevSequence:
    """BEV images of `seq`, from the cache when it holds an entry for exactly these settings.

    source: identity of the raw data (loader, path, sequence), used in the key only.
    bev: kind ('density'|'height'), range_m, z_range_m, voxel_m, pixel_m, density_cap, height_clip_m,
         aggregate (latest n scans merged into each frame), subsample_m.
    """
    settings = {'source': source, 'bev': bev, 'version': CACHE_VERSION}
    safe = ''.join(c if c.isalnum() or c in '-_' else '_' for c in seq.name)[-60:]
    entry = Path(cache_dir) / 'bev' / f'{safe}-{config_hash(settings, 12)}'
    build_once(Path(cache_dir) / 'locks' / f'bev-{entry.name}.lock',  # bev/ holds entries only
               lambda: (entry / 'meta.json').is_file(), lambda: _build(seq, settings, bev, entry, progress))
    return BevSequence(name=seq.name, images=np.load(entry / 'images.npy', mmap_mode='r'),
                       positions=np.load(entry / 'positions.npy'), times=np.load(entry / 'times.npy'))


def _build(seq: LidarSequence, settings: dict, bev: dict, entry: Path, progress: bool) -> None:
    geometry = {k: bev[k] for k in ('range_m', 'z_range_m', 'voxel_m', 'pixel_m')}
    extra = {'cap': bev['density_cap']} if bev['kind'] == 'density' else {'height_clip_m': bev['height_clip_m']}
    keep = subsample_by_distance(seq.poses[:, :3, 3], bev['subsample_m'])
    images, kept, empty = [], [], 0
    for i in tqdm(keep, desc=f'BEV {seq.name}', unit='scan', disable=not progress, leave=False):
        pts = aggregate(seq, int(i), bev['aggregate']) if bev['aggregate'] > 1 else seq.points(int(i))[:, :3]
        img = bev_image(pts, kind=bev['kind'], **geometry, **extra)
        if not img.any():
            empty += 1
            continue
        images.append(img)
        kept.append(i)
    kept = np.asarray(kept, dtype=np.int64)
    entry.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=entry.parent, prefix='.tmp-'))
    try:
        np.save(tmp / 'images.npy', np.stack(images) if images else np.zeros((0, 1, 1), np.uint8))
        np.save(tmp / 'positions.npy', seq.poses[kept, :3, 3].astype(np.float64))
        np.save(tmp / 'times.npy', np.asarray(seq.times, dtype=np.float64)[kept])
        np.save(tmp / 'source_index.npy', kept)
        meta = {'name': seq.name, 'settings': settings, 'frames': int(len(kept)),
                'scans': int(len(seq)), 'skipped_empty': empty}
        (tmp / 'meta.json').write_text(json.dumps(meta, indent=2, default=str))
        if entry.exists():
            shutil.rmtree(entry)
        tmp.rename(entry)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
