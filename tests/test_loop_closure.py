"""The online loop detector (loop_closure.py, slam/) on scans of the debug world: a revisit is closed and nothing
inside the exclusion window is; save/load continues with the same closures; learning runs on odometry
positions and takes loop positives only from verified closures; the optional extras skip cleanly."""
import builtins
import sys
import threading
import types

import numpy as np
import pytest
import torch

from datasets.synthetic import sensor_scan, session_trajectory
from loop_closure import Closure, LoopDetector
from memory.batches import mine_triplets
from memory.items import Items
from memory.mining import BRANCH_LOOP, BRANCH_NEAREST, BRANCH_PARTNER, mine_negatives, select_positives
from metrics import detection_scores
from slam.icp import downsample, icp, yaw_pose
from slam.odometry import kiss_icp_available
from slam.yaw import relative_yaw
from utils.config import ConfigError, load_config
from utils.io import CheckpointError, atomic_torch_save

WORLD = {'length_scale': 0.025, 'azimuth_scale': 0.1}  # configs/debug.yaml's world
EXCLUSION_S = 2.0  # debug.yaml's: route 'roads' (30 scans, 7 s) revisits its start from scan 16 on


@pytest.fixture(scope='module')
def ckpt(tmp_path_factory):
    """A debug-size model.pth with its config, as train_offline.py writes it (untrained weights)."""
    from models.bevplace import build_model
    cfg = load_config(['configs/debug.yaml'])
    path = tmp_path_factory.mktemp('lc') / 'model.pth'
    atomic_torch_save(path, {'model': build_model(cfg['model']).state_dict(), 'config': cfg})
    return path


@pytest.fixture(scope='module')
def scans():
    """Session 0 of the debug 'roads' route (30 scans, revisiting from scan 16 on): points, poses,
    times."""
    poses, times = session_trajectory('roads', WORLD, 0)
    points = [sensor_scan('roads', WORLD, 0, i, azimuth_scale=0.25)[0] for i in range(len(times))]
    return points, poses, times


def detector(ckpt, *extra):
    return LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', 'loop_closure.odometry=given',
                                        f'loop_closure.exclusion_s={EXCLUSION_S}', 'loop_closure.threshold=2.0',
                                        'loop_closure.top_k=5', *extra)


def feed(det, scans, frames):
    points, poses, times = scans
    return [det.add(points[i], float(times[i]), poses[i]) for i in frames]


def test_revisit_is_closed_and_nothing_inside_the_exclusion_window(ckpt, scans):
    points, poses, times = scans
    out = feed(detector(ckpt, 'loop_closure.learning=frozen'), scans, range(len(times)))
    closures = [c for per in out for c in per]
    assert closures and all(c.match_stamp < c.query_stamp - EXCLUSION_S for c in closures)
    gt = poses[:, :3, 3]
    verified = [c for c in closures if c.verified]
    true = [c for c in verified if np.linalg.norm(gt[c.query_id] - gt[c.match_id]) <= 5.0]
    assert len(true) >= 5 and all(c.query_id >= 16 for c in true)  # the return to the start is closed
    assert len(true) >= 0.8 * len(verified)  # verification rejects most wrong candidates of a random network
    for c in true:  # the registration puts the query where it is relative to its match
        rel = np.linalg.inv(poses[c.match_id]) @ poses[c.query_id]
        assert np.linalg.norm(c.pose[:3, 3] - rel[:3, 3]) < 1.0 and 0.0 <= c.distance <= 2.0


def test_save_and_load_continue_with_the_same_closures(ckpt, scans, tmp_path):
    """Saved after 21 scans, mid stream batch (debug's ocl.stream_batch is 2): the pending frame is part of
    the file, and the resumed detector closes and learns as the one that never stopped."""
    n, cut = len(scans[2]), 21
    args = ('loop_closure.learning=sync', 'loop_closure.publish_every=2')
    uninterrupted = detector(ckpt, *args)
    whole = feed(uninterrupted, scans, range(n))
    first = detector(ckpt, *args)
    feed(first, scans, range(cut))
    assert [f.index for f in first.learner.pending] == [cut - 1]
    first.save(tmp_path / 'det.pth')
    resumed = LoopDetector.load(tmp_path / 'det.pth')
    # the session's closures, the timings and the learner's counts and lag so far are part of the file
    full = lambda c: (c.query_id, c.match_id, c.query_stamp, c.match_stamp, c.distance, c.yaw_deg,  # noqa: E731
                      c.verified, c.fitness, c.rmse_m, None if c.pose is None else c.pose.tolist())
    assert [full(c) for c in resumed.closures] == [full(c) for c in first.closures] and first.closures
    assert np.array_equal(resumed.timings.rows(), first.timings.rows()) and len(first.timings) == cut
    assert resumed.lag() == first.lag()
    rest = feed(resumed, scans, range(cut, n))
    key = lambda per: [(c.query_id, c.match_id, c.verified) for c in per]  # noqa: E731
    assert [key(p) for p in whole[cut:]] == [key(p) for p in rest] and any(rest)
    # Distances agree to float32 rounding, not bitwise: the database search is a BLAS product over a buffer
    # that the loaded detector allocates anew, and the kernel's summation order follows its alignment.
    dist = lambda outs: [c.distance for per in outs for c in per]  # noqa: E731
    assert dist(rest) == pytest.approx(dist(whole[cut:]), abs=1e-5)
    assert first.lag()['publishes'] >= 1  # the round trip covers refreshed query weights too
    assert resumed.method.steps == uninterrupted.method.steps  # the pending frame was learnt, in its batch
    for a, b in zip(resumed.method.model.parameters(), uninterrupted.method.model.parameters()):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_latency_and_lag_cover_the_last_report_window_scans(ckpt, scans, tmp_path):
    """A detector runs for days: its per-scan timings and the learner's per-frame seconds keep the last
    loop_closure.report_window scans, not every scan, and a save and load keep that window."""
    det = detector(ckpt, 'loop_closure.learning=sync', 'loop_closure.report_window=4')
    feed(det, scans, range(7))
    assert det.db.size == 7 and len(det.timings) == 4 and len(det.learner.learn_s) == 4
    det.save(tmp_path / 'det.pth')
    resumed = LoopDetector.load(tmp_path / 'det.pth')
    np.testing.assert_array_equal(resumed.timings.rows(), det.timings.rows())
    assert resumed.latency() == det.latency() and resumed.lag() == det.lag()
    feed(resumed, scans, range(7, 9))
    np.testing.assert_array_equal(resumed.timings.rows()[:2], det.timings.rows()[2:])  # the two oldest went


def test_a_detector_saved_before_a_new_config_key_loads_with_its_default(ckpt, scans, tmp_path):
    """A file saved by an earlier commit lacks keys added since (here loop_closure.kiss_icp.max_points_per_voxel):
    they take their defaults; so do the state entries a file of session 25 lacks (stamp, closed flag,
    closures, timings, the learner's lag); a key this repository no longer has is a one-line error naming it."""
    det = detector(ckpt, 'loop_closure.learning=sync')
    feed(det, scans, range(3))
    det.save(tmp_path / 'det.pth')
    sd = torch.load(tmp_path / 'det.pth', weights_only=False)
    del sd['config']['loop_closure']['kiss_icp']['max_points_per_voxel']
    for key in ('stamp', 'closed', 'closures', 'timings', 'track_s'):
        del sd[key]
    del sd['learner']['lag'], sd['learner']['learn_s']
    torch.save(sd, tmp_path / 'old.pth')
    old = LoopDetector.load(tmp_path / 'old.pth')
    assert old.cfg['loop_closure']['kiss_icp']['max_points_per_voxel'] == 20
    assert (old.closures, len(old.timings), len(old.track_s), old.closed, old._stamp) == ([], 0, 0, False, None)
    assert len(old.learner.lag) == 0 and old.learner.learned == 3 and old.lag()['learn_ms_per_frame_mean'] == 0.0
    feed(old, scans, range(3, 5))  # and goes on
    sd['config']['loop_closure']['retired_key'] = 1
    torch.save(sd, tmp_path / 'alien.pth')
    with pytest.raises(CheckpointError, match=r"alien.pth: saved with settings .*'loop_closure.retired_key'"):
        LoopDetector.load(tmp_path / 'alien.pth')


def test_learning_without_ground_truth_uses_only_verified_loops(ckpt, scans):
    """Poses with 8 m of drift by the return to the start: position mining alone would miss or fake loops;
    every loop positive the learner trains on is a pair that ICP verified."""
    points, poses, times = scans
    drifted = poses.copy()
    drifted[:, 0, 3] += np.linspace(0.0, 8.0, len(times))
    det = detector(ckpt, 'loop_closure.learning=sync', 'methods.oclplace.gamma_s=2.0')
    loop_pairs = []
    count = det.method.count_batch

    def record(batch):  # every (anchor, positive) chosen by the loop rule of Eq. 16
        fid = batch.items.frame_id
        loop = batch.branch == BRANCH_LOOP
        loop_pairs.extend(zip(fid[batch.anchor[loop]], fid[batch.positive[loop]]))
        count(batch)
    det.method.count_batch = record
    out = [det.add(points[i], float(times[i]), drifted[i]) for i in range(len(times))]
    verified = {frozenset((c.query_id, c.match_id)) for per in out for c in per if c.verified}
    assert det.method.steps > 0 and det.learner.loop_pairs == sum(c.verified for per in out for c in per)
    assert loop_pairs and {frozenset(map(int, p)) for p in loop_pairs} <= verified


def test_a_checkpoint_brings_its_network_and_data_not_the_run_that_wrote_it(scans, tmp_path):
    """An offline model in the shared cache stores the config of whichever run built it: a source-only lead
    run's method, seed and online settings must not reach a detector built from it (one that never learned)."""
    from models.bevplace import build_model
    run = ['method.name=source_only', 'seed=7', 'ocl.stream_batch=3', 'memory.size=40',
           'synthetic.environments.city.eval.revisit_radius_m=4.0']
    stored = load_config(['configs/debug.yaml'], run)
    path = tmp_path / 'model.pth'
    atomic_torch_save(path, {'model': build_model(stored['model']).state_dict(), 'config': stored})
    det = detector(path, 'loop_closure.learning=sync')
    cfg, debug = det.cfg, load_config(['configs/debug.yaml'])
    assert cfg['method']['name'] == 'oclplace' and cfg['seed'] == 0  # default.yaml's, not the run's
    assert cfg['ocl'] == debug['ocl'] and cfg['memory'] == debug['memory']  # the files given, not the run's
    assert cfg['synthetic']['environments']['city']['eval']['revisit_radius_m'] == 4.0  # its data stay,
    assert cfg['model'] == stored['model']  # and its network
    feed(det, scans, range(len(scans[2])))
    assert det.method.name == 'oclplace' and det.method.steps > 0


def test_without_verification_no_closure_is_learnt_as_a_loop(ckpt, scans):
    """loop_closure.verify.enabled=false marks every accepted candidate verified for the caller, but only
    closures ICP verified become loop positives (DESIGN: drift cannot teach a wrong loop)."""
    det = detector(ckpt, 'loop_closure.learning=sync', 'loop_closure.verify.enabled=false')
    out = feed(det, scans, range(12))
    assert any(c.verified for per in out for c in per)
    assert det.learner.loop_pairs == 0 and len(det.learner.loops) == 0


def test_the_match_is_placed_where_the_registration_puts_it():
    """A match <- query pose of 90 deg yaw and t = (2, 0, 0) puts the match's origin at -R^T t = (0, 2, 0) in
    the query's frame; a query at (10, 0, 0) turned by 90 deg puts it at (8, 0, 0) in odometry."""
    cfg = load_config(['configs/debug.yaml'], ['loop_closure.learning=frozen'])
    from models.bevplace import build_model
    det = LoopDetector(cfg, build_model(cfg['model']).state_dict())
    image = np.full(det.db.images.shape[1:], 7, np.uint8)
    det.db.append(np.zeros(det.db.desc.shape[1], np.float32), image, 1.5, np.eye(4), np.zeros((0, 3), np.float32))
    det.first_id, det.session = 40, 2
    rz90 = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    pose, query_pose = np.eye(4), np.eye(4)
    pose[:3, :3], pose[:3, 3] = rz90, [2.0, 0, 0]
    query_pose[:3, :3], query_pose[:3, 3] = rz90, [10.0, 0, 0]
    c = Closure(query_id=5, match_id=0, query_stamp=9.0, match_stamp=1.5, distance=0.1, yaw_deg=90.0,
                verified=True, fitness=1.0, rmse_m=0.1, pose=pose)
    f = det._placed_match(c, query_pose)
    np.testing.assert_allclose(f.position, [8.0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(f.position, (query_pose @ np.linalg.inv(pose))[:3, 3], atol=1e-12)  # world <- match
    assert (f.index, f.time, f.env) == (40, 1.5, 2) and (f.image == 7).all()


def test_loop_gate_decides_revisits_whatever_the_positions_say():
    """memory.mining with verified loops: a pair far apart in time is a positive exactly when a loop joins it."""
    items = Items.empty(3, (4, 4), 2)
    items.positions[:] = [[0, 0, 0], [1, 0, 0], [30, 0, 0]]  # frame 2: the same place, 30 m of drift
    items.times[:] = [0.0, 1.0, 100.0]
    items.frame_id[:] = [0, 1, 2]
    pos, branch = select_positives(np.array([0]), items, 5.0, 10.0, loops=np.array([[False, False, True]]))
    assert pos[0] == 2 and branch[0] == BRANCH_LOOP
    items.positions[2] = [0.5, 0, 0]  # close in position but never verified: not a loop positive
    pos, branch = select_positives(np.array([0]), items, 5.0, 10.0, loops=np.zeros((1, 3), bool))
    assert pos[0] == 1 and branch[0] == BRANCH_NEAREST
    assert select_positives(np.array([0]), items, 5.0, 10.0)[1][0] == BRANCH_LOOP  # without a gate: positions


def test_loop_gate_keeps_a_verified_loop_out_of_the_negatives():
    """Frame 2 is the anchor's place seen again, 30 m off by drift: hardest by descriptor, yet never a negative."""
    items = Items.empty(4, (4, 4), 2)
    items.positions[:] = [[0, 0, 0], [1, 0, 0], [30, 0, 0], [60, 0, 0]]
    items.times[:] = [0.0, 1.0, 100.0, 200.0]
    items.frame_id[:] = [0, 1, 2, 3]
    items.desc[:] = [[0, 0], [0.1, 0], [0.2, 0], [1.0, 0]]
    assert mine_negatives(np.array([0]), np.array([1]), items, 10.0, 1)[0][0, 0] == 2  # by odometry alone
    neg, valid = mine_negatives(np.array([0]), np.array([1]), items, 10.0, 2,
                                loops=np.array([[False, False, True, False]]))
    assert neg[0].tolist() == [3, -1] and valid[0].tolist() == [True, False]


def test_the_miner_asks_the_loop_gate_once_per_batch():
    """mine_triplets hands one answer of the gate to positive selection and negative mining alike, its rows
    following the anchors that keep a positive."""
    items = Items.empty(5, (4, 4), 2)
    items.positions[:] = [[0, 0, 0], [1, 0, 0], [30, 0, 0], [60, 0, 0], [90, 0, 0]]  # 2 and 4: frame 0's place
    items.times[:] = [0.0, 1.0, 100.0, 200.0, 300.0]                               # again, drifted
    items.frame_id[:] = [0, 1, 2, 3, 4]
    items.partner[:] = [1, 0, 3, 2, -1]
    items.desc[:] = [[0, 0], [0.1, 0], [0.2, 0], [1.0, 0], [0.05, 0]]
    calls = []

    def gate(a, b):  # frame 0 and frames 2 and 4 are joined by verified loops
        calls.append((a.tolist(), b.tolist()))
        a, b = a[:, None], b[None, :]
        return ((a == 0) & np.isin(b, [2, 4])) | (np.isin(a, [2, 4]) & (b == 0))

    batch = mine_triplets(items, np.array([3, 0, 1]), 5.0, 0.5, 1, 10.0, True, 'stm', gate)
    assert calls == [([3, 0, 1], [0, 1, 2, 3, 4])]  # once, for every anchor
    frame = batch.items.frame_id
    # 3 has no positive (its partner lies 30 m away, and no loop joins it) and is dropped; 0's positive is its
    # nearest loop, 1's its partner
    assert frame[batch.anchor].tolist() == [0, 1] and frame[batch.positive].tolist() == [2, 0]
    assert batch.branch.tolist() == [BRANCH_LOOP, BRANCH_PARTNER]
    # frame 4 is the hardest candidate of both, but a loop of 0: never 0's negative (the gate's row of 0, not 3's)
    assert frame[batch.negatives[:, 0]].tolist() == [1, 4] and batch.valid.all()


def test_background_learning_reports_its_lag(ckpt, scans):
    det = detector(ckpt, 'loop_closure.learning=background', 'loop_closure.max_lag_frames=2')
    feed(det, scans, range(len(scans[2])))
    det.close()
    lag = det.lag()
    assert lag['learned'] + lag['skipped'] == len(scans[2]) and lag['learned'] > 0
    assert lag['frames_behind_max'] <= 2 and lag['seconds_behind_max'] >= 0.0
    lat = det.latency()
    assert set(lat) == {'odometry', 'bev', 'descriptor', 'search', 'verification', 'learning', 'query'}


def test_new_session_starts_an_empty_database_and_keeps_learning(ckpt, scans):
    det = detector(ckpt, 'loop_closure.learning=sync')
    feed(det, scans, range(10))
    det.new_session()
    assert det.db.size == 0 and det.first_id == 10 and det.method.env == 1
    assert feed(det, scans, range(3)) == [[], [], []]  # no match into the earlier session


def spy_on_boundaries(det) -> list:
    """Records ('end', env, frames the method observed in env, frames pending) and ('begin', env) calls."""
    calls, m = [], det.method
    end, begin = m.end_env, m.begin_env
    m.end_env = lambda env: (calls.append(('end', env, m.counters['frames'], len(det.learner.pending))),
                             end(env))
    m.begin_env = lambda env: (calls.append(('begin', env)), begin(env))
    return calls


def test_a_session_ends_as_an_environment_of_run_ocl(ckpt, scans):
    """new_session learns the pending partial batch (21 scans, batches of 2), then ends the old session
    (OCLPlace consolidates its LTM to the budget), then begins the new one; close learns the last batch."""
    det = detector(ckpt, 'loop_closure.learning=sync', 'memory.tau_neg_m=3.0', 'methods.oclplace.ltm_budget=3')
    calls = spy_on_boundaries(det)
    feed(det, scans, range(21))
    assert len(det.learner.pending) == 1 and len(det.method.ltm) > 3
    det.new_session()
    assert calls == [('end', 0, 21, 0), ('begin', 1)] and len(det.method.ltm) == 3
    feed(det, scans, range(3))
    det.close()  # the stream's end ends its session too
    assert det.method.counters['frames'] == 3 and not det.learner.pending
    assert calls[2:] == [('end', 1, 3, 0)]
    with pytest.raises(RuntimeError, match=r'LoopDetector.add: the detector was closed.*new_session\(\)'):
        feed(det, scans, range(1))
    det.close()  # once only
    det.new_session()  # the closed session has ended already: no second end_env
    assert calls[3:] == [('begin', 2)]
    feed(det, scans, range(3))
    assert det.method.counters['frames'] == 2 and len(det.learner.pending) == 1  # one batch of 2 learnt


def test_background_learning_flushes_in_its_worker_at_a_session_boundary(ckpt, scans, tmp_path):
    """The worker learns the pending batch after the frames queued before it, and new_session waits for it."""
    det = detector(ckpt, 'loop_closure.learning=background', 'loop_closure.max_lag_frames=50')
    calls = spy_on_boundaries(det)
    threads, observe = [], det.method.observe
    det.method.observe = lambda frames: (threads.append(threading.current_thread().name), observe(frames))[1]
    feed(det, scans, range(5))
    det.new_session()
    assert calls == [('end', 0, 5, 0), ('begin', 1)]
    feed(det, scans, range(3))
    det.close()
    assert det.method.counters['frames'] == 3 and det.lag()['skipped'] == 0
    # session 0: two full batches and the flushed one; session 1: one full, one flushed at close
    assert len(threads) == 5 and set(threads) == {'oclplace-learner'}
    det.new_session()  # after close: the worker starts again
    feed(det, scans, range(2))
    det.drain()
    assert len(threads) == 6 and threads[-1] == 'oclplace-learner'
    det.close()
    det.save(tmp_path / 'det.pth')
    loaded = LoopDetector.load(tmp_path / 'det.pth')  # closed, with a worker its construction started
    assert loaded.closed and loaded.learner._worker is not None
    loaded.close()  # stops that worker; the session ended before the save
    assert loaded.learner._worker is None and loaded.method.env == 2


def test_bev_yaw_and_icp_recover_a_known_motion(scans):
    from models.bev import density_image
    points = scans[0][3][:, :3].astype(np.float64)
    a = np.deg2rad(30.0)
    rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = points @ rot.T  # the same scene seen by a sensor turned by -30 deg: landmarks at +30 deg
    img = lambda p: density_image(p, 40.0, 0.4, 1.25)  # noqa: E731
    yaw = relative_yaw(img(moved), img(points))  # query = moved, match = original: Rz(yaw) moved -> original
    assert abs(yaw + 30.0) <= 3.0
    q, m = (downsample(p, 1.0, 40.0, 3000, 0.5) for p in (moved, points))
    reg = icp(q, m, yaw_pose(yaw), 20, 3.0, 0.6)
    assert reg.fitness > 0.9 and reg.rmse_m < 0.35 and np.allclose(reg.pose[:3, :3], rot.T, atol=0.02)


def test_detection_scores_by_hand():
    pos = np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [0.5, 0, 0], [10, 7, 0], [30, 0, 0]], float)
    times = np.arange(6) * 10.0
    # scan 3 closes with 0 (TP), scan 4 with 0 (FP: 12 m away), scan 5 none (not a revisit)
    s = detection_scores(np.array([-1, -1, -1, 0, 0, -1]), pos, times, 5.0, 5.0)
    assert (s['tp'], s['fp'], s['fn'], s['n_revisits']) == (1, 1, 0, 1) and s['f1'] == pytest.approx(2 / 3)
    s = detection_scores(np.array([-1, -1, -1, -1, 1, -1]), pos, times, 5.0, 5.0, fp_radius_m=8.0)
    assert (s['tp'], s['fp'], s['fn'], s['ignored']) == (0, 0, 1, 1) and s['f1'] == 0.0


def test_loop_closure_config_is_strict():
    with pytest.raises(ConfigError, match="loop_closure.learning' must be one of frozen, sync, background"):
        load_config(overrides=['loop_closure.learning=fast'])
    with pytest.raises(ConfigError, match="unknown key 'loop_closure.verify.fitness'"):
        load_config(overrides=['loop_closure.verify.fitness=0.3'])
    with pytest.raises(ConfigError, match=r"loop_closure.verify.min_fitness' must be in \[0, 1\]"):
        load_config(overrides=['loop_closure.verify.min_fitness=1.5'])
    with pytest.raises(ConfigError, match="loop_closure.environment names 'moon'"):
        load_config(overrides=['loop_closure.environment=moon'])


def test_an_aggregated_environment_is_refused_naming_where_it_was_chosen(ckpt, tmp_path):
    """The detector takes one scan per add: an environment whose images aggregate scans (aerial) is refused
    with the file or override that chose it and the checkpoint whose config fixes the aggregation."""
    chosen = tmp_path / 'aerial.yaml'
    chosen.write_text('loop_closure: {environment: aerial}\n')
    with pytest.raises(ConfigError, match=rf"^{chosen} and the config stored in {ckpt}: key "
                                          r"loop_closure.environment: 'aerial' aggregates 10 scans per image"):
        LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', str(chosen))
    # the checkpoint's aggregation stands, whatever a file says: the override is not named as its source
    with pytest.raises(ConfigError, match=rf"^command line and the config stored in {ckpt}: key "):
        LoopDetector.from_checkpoint(ckpt, 'loop_closure.environment=aerial',
                                     'synthetic.environments.aerial.aggregate=2')
    # no environment chosen: the protocol order's first one, and the key named is the order
    with pytest.raises(ConfigError, match=rf"^command line and the config stored in {ckpt}: key synthetic.order "
                                          r"\(its first environment: loop_closure.environment is empty\): 'aerial'"):
        LoopDetector.from_checkpoint(ckpt, 'synthetic.order=[aerial,roads]')


@pytest.fixture
def no_extras(monkeypatch):
    """kiss_icp and map_closures not importable, whether installed or not."""
    real_import = builtins.__import__

    def fake_import(name, *args, **kw):
        if name.split('.')[0] in ('kiss_icp', 'map_closures'):
            raise ImportError(f'No module named {name!r}')
        return real_import(name, *args, **kw)
    for mod in [m for m in sys.modules if m.split('.')[0] in ('kiss_icp', 'map_closures')]:
        monkeypatch.delitem(sys.modules, mod)
    monkeypatch.setattr(builtins, '__import__', fake_import)


def test_without_kiss_icp_a_pose_is_needed_and_the_message_says_how(ckpt, scans, no_extras):
    assert not kiss_icp_available()
    det = LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', 'loop_closure.learning=frozen')  # odometry=auto
    with pytest.raises(ValueError, match='kiss-icp is not installed'):
        det.add(scans[0][0], 0.0)
    assert det.add(scans[0][0], 0.0, scans[1][0]) == []  # with a pose it works
    with pytest.raises(ImportError, match='pip install kiss-icp'):
        LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', 'loop_closure.odometry=kiss_icp')


def test_kiss_icp_is_built_with_the_loop_closure_kiss_icp_settings(ckpt, scans, monkeypatch):
    """loop_closure.kiss_icp's max range, voxel size and points per voxel are what KISS-ICP is built with (a
    stand-in package records its config, so this runs without the optional extra)."""
    built = []

    class KissICP:
        def __init__(self, config):
            built.append(config)
            self.adaptive_threshold, self.last_pose = None, np.eye(4)

        def register_frame(self, points, stamps):
            pass
    package, config, kiss = (types.ModuleType(n) for n in ('kiss_icp', 'kiss_icp.config', 'kiss_icp.kiss_icp'))
    config.KISSConfig = lambda: types.SimpleNamespace(data=types.SimpleNamespace(), mapping=types.SimpleNamespace())
    kiss.KissICP = KissICP
    for module in (package, config, kiss):
        monkeypatch.setitem(sys.modules, module.__name__, module)
    det = LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', 'loop_closure.learning=frozen',
                                       'loop_closure.odometry=kiss_icp', 'loop_closure.kiss_icp.max_range_m=40.0',
                                       'loop_closure.kiss_icp.voxel_m=0.5',
                                       'loop_closure.kiss_icp.max_points_per_voxel=5')
    det.add(scans[0][0], 0.0)
    (cfg,) = built
    assert (cfg.data.max_range, cfg.data.deskew, cfg.mapping.voxel_size) == (40.0, False, 0.5)
    assert cfg.mapping.max_points_per_voxel == 5
    with pytest.raises(ConfigError, match='loop_closure.kiss_icp.max_points_per_voxel'):
        load_config(['configs/debug.yaml'], ['loop_closure.kiss_icp.max_points_per_voxel=0'])


@pytest.mark.skipif(not kiss_icp_available(), reason='kiss-icp not installed (optional extra)')
def test_kiss_icp_odometry_follows_a_known_motion(ckpt):
    """One 'campus' scan seen from a sensor that moves 1 m forward per scan: KISS-ICP's poses follow it."""
    points = sensor_scan('campus', WORLD, 0, 0, azimuth_scale=0.25)[0].copy()
    det = LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', 'loop_closure.learning=frozen',
                                       'loop_closure.odometry=kiss_icp')
    for k in range(8):
        scan = points.copy()
        scan[:, 0] -= k  # the scene 1 m further back each scan
        det.add(scan, 0.1 * k)
    assert np.allclose(det.db.poses[:8, 0, 3], np.arange(8), atol=0.2)
    assert np.allclose(det.db.poses[:8, 1:3, 3], 0.0, atol=0.2)


@pytest.mark.skipif(not kiss_icp_available(), reason='kiss-icp not installed (optional extra)')
def test_save_and_load_keep_kiss_icp_map_motion_and_threshold(ckpt, tmp_path):
    """A detector saved mid-stream and loaded continues KISS-ICP's trajectory exactly as the one that never
    stopped (a fresh local map after the reload would place the next scan at the constant-velocity guess of
    an identity motion, 1 m short)."""
    points = sensor_scan('campus', WORLD, 0, 0, azimuth_scale=0.25)[0].copy()
    scans = [points - np.array([1.0 * k, 0.0, 0.0, 0.0], dtype=points.dtype) for k in range(10)]
    args = ('loop_closure.learning=frozen', 'loop_closure.odometry=kiss_icp')
    whole = LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', *args)
    for k, scan in enumerate(scans):
        whole.add(scan, 0.1 * k)
    first = LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', *args)
    for k, scan in enumerate(scans[:5]):
        first.add(scan, 0.1 * k)
    first.save(tmp_path / 'detector.pt')
    resumed = LoopDetector.load(tmp_path / 'detector.pt')
    for k, scan in enumerate(scans[5:], start=5):
        resumed.add(scan, 0.1 * k)
    assert np.allclose(resumed.db.poses[:10], whole.db.poses[:10], atol=1e-6)
    state = resumed._odometry.state_dict()
    assert len(state['map']) > 0 and state['deviations'].shape == (10, 4, 4)


class _StepOdometry:
    """A stand-in for KissOdometry: each update moves the sensor 0.5 m along x."""

    def __init__(self):
        self.updates = 0

    def update(self, points, stamp):
        self.updates += 1
        pose = np.eye(4)
        pose[0, 3] = 0.5 * self.updates
        return pose

    def state_dict(self):
        return {}


def test_track_moves_the_odometry_and_stores_nothing(ckpt, scans, tmp_path):
    points = scans[0]
    # odometry=auto: KISS-ICP's slot
    det = LoopDetector.from_checkpoint(ckpt, 'configs/debug.yaml', 'loop_closure.learning=frozen')
    det._odometry = odo = _StepOdometry()
    det.add(points[0], 0.0)
    for k in range(3):  # three scans between the two keyframes: the odometry's only
        assert det.track(points[0], 0.1 + 0.1 * k)[0, 3] == 0.5 * (k + 2)
    det.add(points[1], 0.4)
    assert det.db.size == 2 and odo.updates == 5 and len(det.timings) == 2
    np.testing.assert_allclose(det.db.poses[:2, 0, 3], [0.5, 2.5])  # the keyframe after the tracked scans
    with pytest.raises(ValueError, match='LoopDetector.track: stamp 0.2 s precedes'):
        det.track(points[0], 0.2)
    det.track(points[0], 0.6)
    with pytest.raises(ValueError, match='LoopDetector.add: stamp 0.5 s precedes the previous scan.s 0.6 s'):
        det.add(points[1], 0.5)  # after a tracked scan, not only after the last keyframe
    assert len(det.track_s) == 4 and det.latency()['track']['max_ms'] > 0.0  # the refused scan is not timed
    det.save(tmp_path / 'det.pth')
    resumed = LoopDetector.load(tmp_path / 'det.pth')
    with pytest.raises(ValueError, match='LoopDetector.add: stamp 0.5 s precedes the previous scan.s 0.6 s'):
        resumed.add(points[1], 0.5)  # the tracked scan's stamp, kept in the file, not the database's 0.4 s
    assert np.array_equal(resumed.track_s.rows(), det.track_s.rows()) and len(resumed.timings) == 2
    given = detector(ckpt, 'loop_closure.learning=frozen')
    with pytest.raises(ValueError, match='LoopDetector.track: no pose given and loop_closure.odometry is given'):
        given.track(points[0], 0.0)
