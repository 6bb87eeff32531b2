"""slam_demo.py end to end on the debug world, and map_closures_run's bookkeeping with a stand-in for the
optional map-closures package: which local maps are revisits, how the maps overlap, and which closures count
as true."""
import json
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest

import slam_demo
from loop_closure import STAGES
from slam.odometry import kiss_icp_available

EVAL = {'revisit_radius_m': 5.0, 'exclusion_s': 30.0}
REPO = Path(__file__).resolve().parents[1]


class Sequence:
    """Scans (a few points ahead of the sensor) along given positions, one per second."""

    def __init__(self, xy: np.ndarray):
        self.poses = np.tile(np.eye(4), (len(xy), 1, 1))
        self.poses[:, :2, 3] = xy
        self.times = np.arange(len(xy), dtype=np.float64)

    def __len__(self) -> int:
        return len(self.times)

    def points(self, i: int) -> np.ndarray:
        return np.array([[1.0, 0.0, 0.0, 0.5], [2.0, 1.0, 0.0, 0.5]], dtype=np.float32)


@pytest.fixture
def closer(monkeypatch):
    """A MapClosures stand-in: records the maps it is given and answers with the closures in `answers`."""
    seen, answers = [], {}

    class MapClosures:
        def __init__(self, config=None):
            pass

        def get_closures(self, query_id, local_map):
            seen.append(np.asarray(local_map))
            return answers.get(query_id, [])

    class Config:
        inliers_threshold = 5

    pkg = types.ModuleType('map_closures')
    monkeypatch.setitem(sys.modules, 'map_closures', pkg)
    monkeypatch.setitem(sys.modules, 'map_closures.config', types.SimpleNamespace(MapClosuresConfig=Config))
    monkeypatch.setitem(sys.modules, 'map_closures.map_closures', types.SimpleNamespace(MapClosures=MapClosures))
    return seen, answers


def closure(source, target, pose, inliers=20):
    return types.SimpleNamespace(source_id=source, target_id=target, number_of_inliers=inliers, pose=pose)


def test_a_route_that_never_returns_has_no_revisited_map(closer):
    """Every map of a straight 400 m drive is older than the exclusion window to the later ones, yet none is a
    revisit: revisits come from positions (the old code compared 4x4 poses column by column)."""
    seen, _ = closer
    seq = Sequence(np.stack([np.arange(0.0, 400.0, 2.0), np.zeros(200)], 1))
    r = slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)
    assert r['maps'] >= 9 and (r['tp'], r['fp'], r['fn']) == (0, 0, 0)
    assert len(seen[1]) > 2 * 21  # the second map starts with the first one's points near its origin


def test_a_return_is_a_revisit_and_its_closure_is_true_only_with_the_true_pose(closer):
    """Out 98 m and back 2 m to the side: the maps of the way back are revisits; a closure of the last map to
    the first is true with their true relative pose and false 20 m off. A map is the unit, as a scan is in
    detection_scores: its closure with the most inliers is its one decision, and a false one is an FP, not
    also an FN; a right pose to its neighbour, no revisit of it, counts nowhere."""
    _, answers = closer
    out = np.arange(0.0, 100.0, 2.0)
    seq = Sequence(np.stack([np.r_[out, out[::-1]], np.r_[np.zeros(50), np.full(50, 2.0)]], 1))
    first = slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)
    assert first['fn'] >= 1 and first['tp'] == first['fp'] == 0
    q = first['maps'] - 1
    start_q, start_0 = first['map_scans'][q][0], first['map_scans'][0][0]
    true = np.linalg.inv(seq.poses[start_0]) @ seq.poses[start_q]  # map 0 <- map q
    answers[q] = [closure(q, 0, true)]
    right = slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)
    assert (right['tp'], right['fp'], right['fn']) == (1, 0, first['fn'] - 1)
    wrong = true.copy()
    wrong[0, 3] += 20.0
    answers[q] = [closure(q, 0, wrong)]
    false = slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)
    assert (false['tp'], false['fp'], false['fn']) == (0, 1, first['fn'] - 1)
    answers[q] = [closure(q, 0, wrong, inliers=10), closure(0, q, true, inliers=30), closure(q, 0, wrong, 4)]
    both = slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)  # the last is below inliers_threshold
    assert (both['tp'], both['fp'], both['fn']) == (1, 0, first['fn'] - 1)
    answers[q] = [closure(q, 0, wrong, inliers=30), closure(q, 0, true, inliers=10)]
    assert slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)['fp'] == 1  # the right one is outvoted
    start_n = first['map_scans'][q - 1][0]  # the map before q: its neighbour, inside the exclusion window
    answers[q] = [closure(q, q - 1, np.linalg.inv(seq.poses[start_n]) @ seq.poses[start_q])]
    near = slam_demo.map_closures_run(seq, seq.poses, seq.poses, EVAL)  # a right pose, but no revisit
    assert (near['tp'], near['fp'], near['ignored'], near['fn']) == (0, 0, 1, first['fn'] - 1)


def test_odometry_error_is_measured_from_the_first_scan():
    seq = Sequence(np.stack([np.arange(0.0, 20.0, 2.0) + 5.0, np.full(10, 3.0)], 1))
    odom = np.linalg.inv(seq.poses[0]) @ seq.poses  # exact odometry, starting at the identity
    assert slam_demo.odometry_error(odom, seq.poses) == {'max_m': 0.0, 'final_m': 0.0}
    odom[5:, 1, 3] += 4.0  # lost 4 m sideways from scan 5 on
    assert slam_demo.odometry_error(odom, seq.poses) == {'max_m': 4.0, 'final_m': 4.0}
    # without kiss-icp the ground-truth poses stand in for the odometry: in the world frame, no error
    assert slam_demo.odometry_error(seq.poses, seq.poses) == {'max_m': 0.0, 'final_m': 0.0}


def test_slam_demo_runs_on_the_debug_world_and_writes_its_record(tmp_path):
    """`python slam_demo.py` on the debug world's one shifted single-scan environment (city), as a user runs
    it: an offline model built into --out, every detector row scored against the ground truth, latency per
    stage, the 10 Hz replay, the trajectory plot, and the report that tables.py --slam prints."""
    out = tmp_path / 'out'
    cmd = [sys.executable, 'slam_demo.py', 'configs/debug.yaml', f'cache_dir={tmp_path / "cache"}', '--out', str(out)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-3000:]
    rec = json.loads((out / 'results.json').read_text())
    assert rec['envs'] == ['city'] and (out / 'trajectories.png').stat().st_size > 0
    kiss = kiss_icp_available()  # without it the ground-truth poses are the odometry, and the rows say so
    online = 'OCLPlace online' + ('' if kiss else slam_demo.GT_ODOMETRY)
    rows = {online, 'frozen offline', 'Scan Context'}
    assert rows <= set(rec['scores'])
    for row in rows:  # one test session: its F1 is that of its own precision and recall
        score = rec['scores'][row]['city']
        p, r = score['precision'], score['recall']
        assert 0.0 <= p <= 1.0 and 0.0 <= r <= 1.0 and score['f1'] == pytest.approx(2 * p * r / (p + r) if p + r else 0.0)
    assert rec['scores']['Scan Context']['city']['f1'] > 0.0  # the debug city's revisits are closed
    assert set(rec['latency_ms']) == {*STAGES, 'query (BEV + descriptor + search)'}
    assert rec['lag']['learned'] + rec['lag']['skipped'] > 0 and rec['lag']['steps'] > 0
    assert list(rec['odometry_error_m']) == ['city/01'] and rec['odometry_substeps'] == {'city': 4 if kiss else 1}
    assert rec['odometry'] == ('kiss_icp' if kiss else 'ground truth')
    assert rec['kiss_icp']['city'] == {'max_range_m': 100.0, 'voxel_m': 1.0, 'max_points_per_voxel': 20}
    assert f'| {online} |' in res.stdout
    assert re.search(r'Odometry error \(m, against the ground truth\): city/01 \d+\.\d at most', res.stdout)


def test_forest_odometry_sees_every_scan_of_its_sensor_with_a_lighter_map():
    """The handheld forest: 16 scans per 2 m frame (a 10 Hz sensor at 1.2 m/s) and a 40 m, 5-points-per-voxel
    KISS-ICP map, which key=value arguments of the command line override; elsewhere 4
    and KISS-ICP's own settings; --odometry-substeps applies everywhere."""
    from utils.config import load_config, split_args
    substeps, overrides = slam_demo.odometry_settings('forest', None)
    cfg = load_config(['configs/cpu.yaml'], overrides)['loop_closure']['kiss_icp']
    assert substeps == 16 and (cfg['max_range_m'], cfg['max_points_per_voxel']) == (40.0, 5)
    assert slam_demo.odometry_settings('campus', None) == (4, [])
    assert slam_demo.odometry_settings('forest', 8)[0] == 8 and slam_demo.odometry_settings('city', 2) == (2, [])
    args = slam_demo.detector_config(['configs/cpu.yaml'], ['loop_closure.kiss_icp.max_range_m=60.0'], 'forest',
                                     {'exclusion_s': 30.0})
    cfg = load_config(*split_args(args))['loop_closure']
    assert (cfg['kiss_icp']['max_range_m'], cfg['kiss_icp']['max_points_per_voxel']) == (60.0, 5)  # the user's wins
    assert (cfg['environment'], cfg['exclusion_s']) == ('forest', 30.0)


@pytest.mark.parametrize('extra, error', [(['--envs', 'nosuch'], 'SystemExit: error: --envs nosuch: not a '
                                           'single-scan environment of the protocol'),
                                          (['--odometry-substeps', '0'], 'must be >= 1, got 0'),
                                          (['--checkpoint', '/nope.pth'], r'/nope\.pth: checkpoint not found')])
def test_bad_arguments_fail_before_the_offline_model_is_trained(tmp_path, extra, error):
    out = tmp_path / 'out'
    with pytest.raises((SystemExit, ValueError)) as e:
        slam_demo.main(['configs/debug.yaml', f'cache_dir={tmp_path / "cache"}', '--out', str(out), *extra])
    assert re.search(error, f'{type(e.value).__name__}: {e.value}')
    assert not (out / 'pretrain').exists() and not (tmp_path / 'cache').exists()
