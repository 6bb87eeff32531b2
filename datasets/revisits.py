"""How much a protocol can measure: revisit structure of test sequences and pair supply of training streams.

Computed from poses and times alone (no scans), with the evaluation's own rules (metrics.py): a query is a
revisit when a frame older than the exclusion window lies within the revisit radius. For each environment it
reports what decides the statistical power of its max-F1 score:

    revisit queries   how many queries are scored as revisits
    segments          separate runs of revisit queries (runs split by more than `gap_frames` non-revisits):
                      neighbouring queries are strongly correlated, so segments, not queries, are the
                      independent units of a bootstrap
    directions        revisits in the same / opposite direction as the matched pass (heading within 45 deg)
    lateral offset    of the query from the nearest searchable frame, across that frame's heading, m
    database support  searchable frames within the radius per revisit query (a query with one marginal
                      match is a coin flip, not a measurement)
    marginal          revisit queries with fewer than eval.min_support such frames: never scored
                      (metrics.marginal_revisits), so left out of every other count here too
    stream pairs      frames of the training stream that get a query-positive partner (PairFormer rule:
                      an earlier frame of the last `window` within [tau_min, tau_pos]): what fills a memory

    python prepare.py --stats --out FILE          # the configured protocol, printed and written as a record
    python tables.py FILE --world                 # the record's table again, for the docs
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from metrics import marginal_revisits, searchable_count
from utils.records import RecordError

# Bump when a change here changes what environment_stats computes: committed world records
# (results/*_world_*.json) carry it in their prepare.stats_key, so the tests then ask for a rerun.
STATS_VERSION = 1


def _heading(poses: np.ndarray) -> np.ndarray:
    return np.arctan2(poses[:, 1, 0], poses[:, 0, 0])


def segments(mask: np.ndarray, gap_frames: int = 2) -> list[tuple[int, int]]:
    """[first, last] frame index of each run of True in `mask`, runs closer than gap_frames + 1 merged."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return []
    cut = np.flatnonzero(np.diff(idx) > gap_frames + 1)
    starts = np.r_[idx[0], idx[cut + 1]]
    ends = np.r_[idx[cut], idx[-1]]
    return [(int(a), int(b)) for a, b in zip(starts, ends)]


def revisit_stats(poses: np.ndarray, times: np.ndarray, radius_m: float, exclusion_s: float,
                  min_support: int = 1, gap_frames: int = 2) -> dict:
    """Revisit structure of one test sequence: poses (N, 4, 4) world <- sensor, times (N,) s.

    Distances are 3-D and use the metric's own arithmetic (metrics.distance_to_past), so a frame at the
    radius counts as it does in the scores; the lateral offset is measured in the ground plane.
    """
    p = np.asarray(poses[:, :3, 3], np.float64)  # the metric's dtype, so its exact test below agrees
    xy = p[:, :2]
    k = searchable_count(times, exclusion_s)  # frame j is searchable for query i iff j < k[i]
    near, marginal = marginal_revisits(p, times, radius_m, exclusion_s, min_support)
    revisit = near & ~marginal
    # Candidates from the tree with a margin, then the exact test: cKDTree compares squared distances, which
    # can round the other way at the radius.
    candidates = cKDTree(p).query_ball_point(p, radius_m * (1 + 1e-9) + 1e-9)
    heading = _heading(poses)
    support = np.zeros(len(xy), int)
    lateral = np.full(len(xy), np.nan)
    opposite = np.zeros(len(xy), bool)
    for i in np.flatnonzero(revisit):
        js = np.asarray([j for j in candidates[i] if j < k[i]], int)
        d = np.sqrt(np.square(p[js] - p[i]).sum(axis=1))
        js, d = js[d <= radius_m], d[d <= radius_m]
        support[i] = js.size
        j = js[np.argmin(d)]
        rel = xy[i] - xy[j]
        lateral[i] = abs(-np.sin(heading[j]) * rel[0] + np.cos(heading[j]) * rel[1])
        opposite[i] = abs(np.angle(np.exp(1j * (heading[i] - heading[j])))) > np.pi / 2
    lat = lateral[revisit]
    return {
        'frames': int(len(xy)),
        'revisit_queries': int(revisit.sum()),
        'segments': len(segments(revisit, gap_frames)),
        'same_direction': int((revisit & ~opposite).sum()),
        'opposite_direction': int((revisit & opposite).sum()),
        'lateral_offset_m': [float(lat.min()), float(np.median(lat)), float(lat.max())] if lat.size else [],
        'min_support': int(support[revisit].min()) if revisit.any() else 0,
        'marginal': int(marginal.sum()),
    }


def stream_pairs(poses: np.ndarray, tau_min_m: float, tau_pos_m: float, window: int = 32) -> int:
    """Frames of a stream (poses (N, 4, 4), in order) that PairFormer gives a partner: some of the previous
    `window` frames lies at a distance d (3-D) with tau_min_m <= d <= tau_pos_m."""
    p = poses[:, :3, 3]
    count = 0
    for i in range(1, len(p)):
        d = np.linalg.norm(p[max(0, i - window):i] - p[i], axis=1)
        count += bool(((d >= tau_min_m) & (d <= tau_pos_m)).any())
    return count


def environment_stats(train: tuple[np.ndarray, np.ndarray], tests: list[tuple[np.ndarray, np.ndarray]],
                      eval_cfg: dict, memory_cfg: dict) -> dict:
    """One environment: (poses, times) of its training stream and of each test sequence, summed over tests."""
    per_seq = [revisit_stats(p, t, eval_cfg['revisit_radius_m'], eval_cfg['exclusion_s'], eval_cfg['min_support'])
               for p, t in tests]
    lat = [s['lateral_offset_m'] for s in per_seq if s['lateral_offset_m']]
    return {
        'train_frames': int(len(train[0])),
        'stream_pairs': stream_pairs(train[0], memory_cfg['tau_min_m'], memory_cfg['tau_pos_m']),
        'test_frames': sum(s['frames'] for s in per_seq),
        'revisit_queries': sum(s['revisit_queries'] for s in per_seq),
        'segments': sum(s['segments'] for s in per_seq),
        'same_direction': sum(s['same_direction'] for s in per_seq),
        'opposite_direction': sum(s['opposite_direction'] for s in per_seq),
        'lateral_offset_m': [min(v[0] for v in lat), max(v[2] for v in lat)] if lat else [],
        'min_support': min((s['min_support'] for s in per_seq if s['revisit_queries']), default=0),
        'marginal': sum(s['marginal'] for s in per_seq),
        'sequences': per_seq,
    }


def format_stats(stats: dict[str, dict]) -> str:
    """A Markdown table of environment_stats per environment."""
    lines = ['| environment | train frames | stream pairs | test frames | revisit queries | segments | '
             'same / opposite | lateral offset m | min support | marginal |', '|---' * 10 + '|']
    for name, s in stats.items():
        lat = '-'.join(f'{v:.1f}' for v in s['lateral_offset_m']) or '-'
        lines.append(f"| {name} | {s['train_frames']} | {s['stream_pairs']} | {s['test_frames']} | "
                     f"{s['revisit_queries']} | {s['segments']} | {s['same_direction']} / "
                     f"{s['opposite_direction']} | {lat} | {s['min_support']} | {s['marginal']} |")
    return '\n'.join(lines)


TABLE_KEYS = ('train_frames', 'stream_pairs', 'test_frames', 'revisit_queries', 'segments', 'same_direction',
              'opposite_direction', 'lateral_offset_m', 'min_support', 'marginal')  # what format_stats reads


def load_stats(path: Path) -> dict[str, dict]:
    """The statistics per environment of a `prepare.py --stats --out` record; a RecordError naming the file
    (and what it lacks) for any other file."""
    try:
        envs = json.loads(Path(path).read_text())['environments']
        missing = sorted({k for s in envs.values() for k in TABLE_KEYS if k not in s})
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, TypeError, KeyError, AttributeError) as e:
        raise RecordError(f'{path}: not a prepare.py --stats record ({type(e).__name__}: {e})') from None
    if missing or not envs:
        raise RecordError(f'{path}: not a prepare.py --stats record (missing {", ".join(missing) or "environments"})')
    return envs
