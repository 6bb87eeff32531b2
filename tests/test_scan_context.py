"""Scan Context (models/scan_context.py) and its reference row: the descriptor on a real KITTI loop pair, the yaw
shift, the vectorised distance against the definition, the online database's searchable prefix, and the row
through run_ocl.py, eval.py --scan-context and tables.py on the tiny protocol (configs/debug.yaml)."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import metrics
import tables
from datasets import cache as cache_module
from datasets.protocol import load_scan_contexts
from models.scan_context import (ScanContextDatabase, pairwise_sc_distance, ring_key, sc_distance,
                                 scan_context)
from tests.scans import hdl64_like_scan
from utils.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]


def _loop_pair_dir() -> Path:
    shared = os.environ.get('OCLPLACE_SHARED')
    base = Path(shared) if shared else REPO.parents[0] / 'shared'
    return base / 'data' / 'kitti_real_loop_pair'


def rotated(points: np.ndarray, degrees: float) -> np.ndarray:
    """Points turned counter-clockwise about z by `degrees` (their azimuth grows by that much)."""
    a = np.deg2rad(degrees)
    out = points.copy()
    out[:, 0] = np.cos(a) * points[:, 0] - np.sin(a) * points[:, 1]
    out[:, 1] = np.sin(a) * points[:, 0] + np.cos(a) * points[:, 1]
    return out


def random_descriptors(rng: np.random.Generator, n: int, rings: int = 20, sectors: int = 60) -> np.ndarray:
    """(n, rings, sectors) float32 heights with about a third of the bins and a fifth of the columns empty."""
    sc = rng.uniform(0.0, 10.0, (n, rings, sectors)) * (rng.random((n, rings, sectors)) < 0.67)
    sc *= rng.random((n, 1, sectors)) < 0.8
    return sc.astype(np.float32)


# ---- the descriptor ----

def test_real_kitti_loop_pair_is_closer_than_every_negative_pair():
    src = _loop_pair_dir()
    names = ['positive/000052', 'positive/004501', 'negative/000088', 'negative/000850']
    if not all((src / f'{n}.bin').is_file() for n in names):
        pytest.skip(f'real KITTI loop pair not found in {src}')
    sc = {n: scan_context(np.fromfile(src / f'{n}.bin', np.float32).reshape(-1, 4)) for n in names}
    loop, _ = sc_distance(sc[names[0]], sc[names[1]])
    negatives = [sc_distance(sc[p], sc[q])[0] for p in names[:2] for q in names[2:]]
    # the data's README: 0.27 for the loop pair, 0.36-0.52 for the four positive-negative pairs
    assert abs(loop - 0.27) < 0.05
    assert all(0.36 - 0.05 < d < 0.52 + 0.05 for d in negatives), negatives
    assert loop < min(negatives)


def test_descriptor_bins_the_largest_height_above_the_ground():
    pts = np.array([[10.0, 0.1, -1.0],     # ring 2 (10 m / 4 m per ring), sector 0: height 1
                    [10.0, 0.1, 0.5],      # same bin, higher: 2.5 wins
                    [-0.1, 30.0, -3.0],    # ring 7, sector 15 (azimuth ~90 deg): below the ground -> 0
                    [0.0, -50.0, 1.0],     # ring 12, sector 45 (azimuth 270 deg): 3
                    [90.0, 0.0, 5.0]])     # beyond 80 m: dropped
    sc = scan_context(pts, voxel_m=0.0)
    assert sc.shape == (20, 60) and sc.dtype == np.float32
    assert sc[2, 0] == 2.5 and sc[12, 45] == 3.0 and np.count_nonzero(sc) == 2
    assert ring_key(sc).shape == (20,) and ring_key(sc)[2] == pytest.approx(2.5 / 60)
    assert ring_key(np.stack([sc, sc])).shape == (2, 20)


@pytest.mark.parametrize('k', [7, -12])
def test_a_scan_rotated_by_k_sectors_is_at_distance_0_with_shift_k(k):
    pts = hdl64_like_scan(30000, np.random.default_rng(0))
    other = hdl64_like_scan(30000, np.random.default_rng(1))  # another place
    a = scan_context(pts, voxel_m=0.0)
    b = scan_context(rotated(pts, k * 6.0), voxel_m=0.0)  # the points turned +k sectors counter-clockwise
    d, shift = sc_distance(a, b)
    assert d < 0.01 and shift == k % 60
    assert sc_distance(a, scan_context(other, voxel_m=0.0))[0] > 0.1  # the test tells places apart
    assert np.allclose(ring_key(a), ring_key(b), atol=0.05)  # rotation invariant (up to boundary points)
    # with the default 0.5 m voxels the grid does not turn with the scan, yet the shift is found
    d, shift = sc_distance(scan_context(pts), scan_context(rotated(pts, k * 6.0)))
    assert d < 0.05 and shift == k % 60


def test_pairwise_distance_equals_the_definition():
    rng = np.random.default_rng(3)
    q, db = random_descriptors(rng, 5), random_descriptors(rng, 7)
    db[0] = np.roll(q[0], 13, axis=1)  # an exact match at shift 13
    db[1] = 0.0                          # an empty scan: no column in common, distance 1
    dist, shift = pairwise_sc_distance(q, db)
    assert dist.shape == shift.shape == (5, 7)
    for i in range(5):
        for j in range(7):
            d, s = sc_distance(q[i], db[j])
            assert dist[i, j] == pytest.approx(d, abs=1e-5) and shift[i, j] == s
    assert dist[0, 0] == pytest.approx(0.0, abs=1e-6) and shift[0, 0] == 13
    assert np.all(dist[:, 1] == 1.0) and np.all((dist >= 0) & (dist <= 1))


# ---- the online database ----

def test_database_searches_only_the_searchable_prefix():
    rng = np.random.default_rng(4)
    sc = random_descriptors(rng, 30)
    db = ScanContextDatabase()
    assert db.query(sc[0], searchable=5) == (-1, float('inf'), 0)  # empty
    assert [db.add(x) for x in sc] == list(range(30)) and len(db) == 30
    query = np.roll(sc[20], -4, axis=1)  # frame 20 is this query turned by +4 sectors
    idx, dist, shift = db.query(query, searchable=21)
    assert (idx, shift) == (20, 4) and dist == pytest.approx(0.0, abs=1e-6)
    assert db.query(query, searchable=0) == (-1, float('inf'), 0)
    for searchable in (1, 8, 20):  # frame 20 itself is out of reach: the best of the prefix instead
        idx, dist, _ = db.query(query, searchable=searchable, num_candidates=searchable)
        full, _ = pairwise_sc_distance(query[None], sc[:searchable])
        assert idx == int(np.argmin(full[0])) and dist == pytest.approx(float(full[0].min()), abs=1e-6)


def test_database_compares_only_the_nearest_ring_keys():
    rng = np.random.default_rng(5)
    sc = random_descriptors(rng, 40)
    db = ScanContextDatabase()
    for x in sc:
        db.add(x)
    query = random_descriptors(rng, 1)[0]
    gap = np.square(ring_key(sc[:30]) - ring_key(query)).sum(axis=1)
    cand = np.sort(np.argsort(gap)[:3])
    full, _ = pairwise_sc_distance(query[None], sc[cand])
    idx, dist, _ = db.query(query, searchable=30, num_candidates=3)
    assert idx == cand[int(np.argmin(full[0]))] and dist == pytest.approx(float(full[0].min()), abs=1e-6)


def test_scan_context_top1_respects_the_exclusion_window():
    rng = np.random.default_rng(6)
    sc = random_descriptors(rng, 25)
    sc[24] = np.roll(sc[23], 2, axis=1)  # a near copy of the previous frame, inside the exclusion window
    times = np.arange(25.0)
    idx, dist = metrics.scan_context_top1(sc, times, exclusion_s=3.0, num_candidates=10)
    k = metrics.searchable_count(times, 3.0)
    assert np.all(idx[k == 0] == -1) and np.all(np.isinf(dist[k == 0]))
    assert np.all(idx[k > 0] < k[k > 0]) and idx[24] != 23


def test_scan_context_settings_are_validated():
    cfg = load_config(None, ['method.name=scan_context', 'methods.scan_context.rings=10'])
    assert cfg['methods']['scan_context']['rings'] == 10
    with pytest.raises(ConfigError, match="methods.scan_context.sectors"):
        load_config(None, ['methods.scan_context.sectors=0'])
    with pytest.raises(ConfigError, match="methods.scan_context.voxel_m"):
        load_config(None, ['methods.scan_context.voxel_m=fine'])
    with pytest.raises(ConfigError, match="unknown key 'methods.scan_context.range_m'"):
        load_config(None, ['methods.scan_context.range_m=40'])


# ---- the reference row, end to end on the tiny protocol ----

def run(*args):
    res = subprocess.run([sys.executable, *map(str, args)], cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, f'{args} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}'
    return res


def test_reference_row_through_run_ocl_eval_and_tables(tmp_path, monkeypatch, capsys):
    cache, runs = tmp_path / 'cache', tmp_path / 'runs'
    run_dir = runs / 'scan_context' / 's0'
    run('run_ocl.py', 'configs/debug.yaml', 'configs/table2/scan_context.yaml', f'cache_dir={cache}',
        f'run_dir={run_dir}')
    res = json.loads((run_dir / 'results.json').read_text())
    assert res['method'] == 'scan_context' and res['envs'] == ['roads', 'city', 'aerial']
    assert res['f1'] == [res['f1'][0]] * 3 and res['forgetting'] == 0.0  # nothing learns: one row, three steps
    assert any(v > 0 for v in res['f1'][0]) and (run_dir / 'done').is_file()
    seq = res['evaluations'][0][0]['sequences'][0]
    assert seq['settings']['distance'] == 'scan_context' and seq['n_queries'] > 0

    out = run('eval.py', '--scan-context', 'configs/debug.yaml', f'cache_dir={cache}', '--out', tmp_path / 'sc.json')
    rows = json.loads((tmp_path / 'sc.json').read_text())['environments']
    assert [r['max_f1'] for r in rows] == res['f1'][0] and '| roads |' in out.stdout

    assert tables.main([str(runs), '--table', '2']) == 0
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith('| Scan Context |'))
    assert f'{100 * res["mf1"]:.2f}' in row

    # the descriptors come from the cache now: building one would fail
    monkeypatch.setattr(cache_module, 'scan_context', lambda *a, **k: 1 / 0)
    cfg = load_config('configs/debug.yaml', [f'cache_dir={cache}'])
    envs = load_scan_contexts(cfg)
    assert [len(s.descriptors) for e in envs for s in e.tests] == [seq_['n_frames'] for r in res['evaluations'][0]
                                                                   for seq_ in r['sequences']]
