"""The synthetic LiDAR world (datasets/synthetic): layout on disk, determinism, idempotence, sessions, motion,
and a realism check of the 64-beam sensor against two real KITTI scans."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from datasets.base import aggregate
from datasets.kitti import KittiSequence, read_back
from datasets.synthetic import (DEFAULT_SETTINGS, ENVIRONMENTS, build_scene, generate_world, sensor_scan,
                                session_trajectories, session_trajectory, validate_settings)
from datasets.synthetic import world

TINY = {'seed': 3, 'length_scale': 0.035, 'azimuth_scale': 0.05, 'frame_spacing_m': 2.0}
TESTS_PER_ENV = {'roads': 2, 'campus': 2, 'city': 1, 'garden': 2, 'forest': 2, 'aerial': 1}  # Table I


@pytest.fixture(scope='module')
def tiny(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp('world')
    return out, generate_world(out, TINY, progress=False)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob('*')) if p.is_file()}


def _mtimes(root: Path) -> dict[str, int]:
    return {str(p.relative_to(root)): p.stat().st_mtime_ns for p in root.rglob('*') if p.is_file()}


def test_every_environment_reads_back_through_the_kitti_loader(tiny):
    out, layout = tiny
    assert ENVIRONMENTS == ('roads', 'campus', 'city', 'garden', 'forest', 'aerial')
    assert list(layout) == list(ENVIRONMENTS)
    for env, info in layout.items():
        assert info['root'] == out / env and info['train'] == '00'
        assert info['test'] == [f'{k:02d}' for k in range(1, TESTS_PER_ENV[env] + 1)]
        for seq_id in [info['train']] + info['test']:
            seq = KittiSequence(info['root'], seq_id)
            assert len(seq) >= 8, (env, seq_id)
            assert (info['root'] / 'sequences' / seq_id / 'calib.txt').read_text().count('\n') == 5
            np.testing.assert_allclose(np.linalg.det(seq.poses[:, :3, :3]), 1.0, atol=1e-9)
            # Times are whole periods of the 10 Hz sensors.
            np.testing.assert_allclose(seq.times * 10, np.round(seq.times * 10), atol=1e-6)
            for i in (0, len(seq) // 2, len(seq) - 1):
                pts = seq.points(i)
                assert pts.shape[1] == 4 and len(pts) > 100, (env, seq_id, i)
                assert seq.dropped_nonfinite[i] == 0
                assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 1


def test_written_poses_are_the_session_trajectories(tiny):
    """Every written sequence reads back as its session's trajectory, and read_back gives the same numbers to
    the bit without the files (what prepare.py --stats counts on)."""
    out, layout = tiny
    for env in ENVIRONMENTS:
        trajectories = session_trajectories(env, TINY)
        assert len(trajectories) == 1 + TESTS_PER_ENV[env]
        for k, (poses, times) in enumerate(trajectories):
            seq = KittiSequence(layout[env]['root'], f'{k:02d}')
            np.testing.assert_allclose(seq.poses, poses, atol=1e-8)
            np.testing.assert_allclose(seq.times, times, atol=1e-6)
            read_poses, read_times = read_back(poses, times)
            assert np.array_equal(seq.poses, read_poses) and np.array_equal(seq.times, read_times), (env, k)
        if env in ('roads', 'forest'):
            steps = np.linalg.norm(np.diff(trajectories[1][0][:, :2, 3], axis=0), axis=1)
            assert steps.max() <= 1.05 * TINY['frame_spacing_m']  # closer in U-turns, most of these tiny sessions
    # the sensor's resolution changes the rays, not the trajectories (REPRODUCE: one revisit table for both presets)
    finer = session_trajectories('campus', {**TINY, 'azimuth_scale': 1.0})
    assert all(np.array_equal(a, b) for s, t in zip(finer, session_trajectories('campus', TINY)) for a, b in zip(s, t))


def test_same_seed_same_bytes_with_any_worker_count_and_other_seed_differs(tiny, tmp_path):
    out, _ = tiny
    again = generate_world(tmp_path / 'again', TINY, envs=('city', 'aerial'), progress=False, workers=2)
    for env in ('city', 'aerial'):
        assert _files(again[env]['root']) == _files(out / env)
    other = generate_world(tmp_path / 'other', {**TINY, 'seed': 4}, envs=('city',), progress=False)
    a, b = _files(other['city']['root']), _files(out / 'city')
    for name in ('sequences/00/velodyne/000000.bin', 'poses/00.txt', 'poses/01.txt'):
        assert a[name] != b[name]


def test_second_call_regenerates_nothing_and_draws_no_progress_bar(tiny, capsys):
    out, layout = tiny
    before = _mtimes(out)
    capsys.readouterr()
    assert generate_world(out, TINY, progress=True) == layout
    assert _mtimes(out) == before
    assert 'synthetic world' not in capsys.readouterr().err  # no empty "0seq" bar once the world is cached


def test_mismatching_or_partial_environment_is_regenerated(tmp_path):
    settings = {**TINY, 'length_scale': 0.0175}
    generate_world(tmp_path, settings, envs=('city', 'garden'), progress=False)
    marker = tmp_path / 'city' / 'world.json'
    garden = _mtimes(tmp_path / 'garden')
    assert json.loads(marker.read_text())['settings'] == validate_settings(settings)
    # A crashed run leaves a temporary folder and no marker; both are cleaned up and the env rebuilt.
    (tmp_path / '.city.partial-crashed').mkdir()
    marker.unlink()
    stale = tmp_path / 'city' / 'sequences' / '00' / 'velodyne' / '000000.bin'
    stale.write_bytes(b'')
    generate_world(tmp_path, settings, envs=('city', 'garden'), progress=False)
    assert marker.is_file() and stale.stat().st_size > 0
    assert not list(tmp_path.glob('.city.*'))
    assert sorted(p.name for p in tmp_path.iterdir()) == ['.lock', 'city', 'garden']
    assert _mtimes(tmp_path / 'garden') == garden
    # Other settings: the environment is rebuilt with them.
    generate_world(tmp_path, {**settings, 'dropout_prob': 0.2}, envs=('garden',), progress=False)
    assert json.loads((tmp_path / 'garden' / 'world.json').read_text())['settings']['dropout_prob'] == 0.2
    assert _mtimes(tmp_path / 'garden') != garden


def test_settings_are_validated():
    assert set(DEFAULT_SETTINGS) >= {'seed', 'frame_spacing_m', 'length_scale', 'azimuth_scale'}
    assert validate_settings({'seed': 1})['seed'] == 1
    with pytest.raises(ValueError, match='frame_spacing'):
        validate_settings({'frame_spacing': 2.0})
    with pytest.raises(ValueError, match='azimuth_scale'):
        validate_settings({'azimuth_scale': 1.5})
    with pytest.raises(ValueError, match='length_scale'):
        validate_settings({'length_scale': 'long'})
    with pytest.raises(ValueError, match='seed'):
        validate_settings({'seed': -1})
    with pytest.raises(ValueError, match="'moon'"):
        generate_world('unused', TINY, envs=('moon',))


@pytest.mark.parametrize('env', ENVIRONMENTS)
def test_protocol_has_statistical_power(env):
    """Full-scale trajectories (no ray casting), scored with the evaluation's own revisit rule: the test
    sequences hold >= 300 revisit queries in >= 4 separate segments, in both directions, at lateral offsets
    up to 4 m and more in U-turns, every scored one with >= 3 database frames in the radius (eval.min_support;
    the marginal ones, mostly the first and last query of a segment, where the old pass comes into or leaves
    the radius, are few); the training stream forms >= 1000 pairs, so M = 1000 fills twice; every test frame
    lies near a train frame."""
    from datasets.revisits import environment_stats
    from utils.config import load_config
    cfg = load_config()
    settings = {'seed': 0}
    trajectories = session_trajectories(env, settings)
    stats = environment_stats(trajectories[0], trajectories[1:], cfg['synthetic']['environments'][env]['eval'],
                              cfg['memory'])
    assert stats['stream_pairs'] >= 1000, stats
    assert stats['revisit_queries'] >= 300 and stats['segments'] >= 4, stats
    assert min(stats['same_direction'], stats['opposite_direction']) >= 50, stats
    # up to the revisit radius: a U-turn's arc passes between and beyond the lanes
    radius = cfg['synthetic']['environments'][env]['eval']['revisit_radius_m']
    assert stats['lateral_offset_m'][0] < 0.5 and 2.0 <= stats['lateral_offset_m'][1] <= radius, stats
    assert stats['min_support'] >= 3 and stats['marginal'] <= 0.07 * stats['revisit_queries'], stats
    train = cKDTree(trajectories[0][0][:, :2, 3])
    for poses, _ in trajectories[1:]:
        assert (train.query(poses[:, :2, 3])[0] < 5.0).mean() > 0.95, env


def test_times_follow_the_platform_speed():
    speeds = {}
    for env in ('roads', 'forest', 'aerial'):
        poses, times = session_trajectory(env, {'seed': 0}, 0)
        speeds[env] = np.linalg.norm(np.diff(poses[:, :2, 3], axis=0), axis=1).sum() / times[-1]
    assert speeds['roads'] == pytest.approx(8.0, rel=0.25)
    assert speeds['forest'] == pytest.approx(1.2, rel=0.35)
    assert speeds['aerial'] == pytest.approx(6.0, rel=0.25)


def test_sessions_differ_but_share_the_static_layout():
    for env in ('roads', 'forest'):
        _, scene0 = build_scene(env, TINY, 0)
        _, scene1 = build_scene(env, TINY, 1)
        assert not (np.array_equal(scene0.boxes.center, scene1.boxes.center)
                    and np.array_equal(scene0.ellipsoids.extinction, scene1.ellipsoids.extinction))
        # The static trees come first and are identical in both sessions.
        n = min(len(scene0.cylinders.radius), len(scene1.cylinders.radius)) // 2
        assert n > 0 and np.array_equal(scene0.cylinders.center[:n], scene1.cylinders.center[:n])
    # Noise-free scans from the same pose with the same ray pattern: the changes show in the points, but
    # most of the scene is the same.
    exact = {**TINY, 'noise_scale': 0.0, 'dropout_prob': 0.0}
    pose = session_trajectory('roads', exact, 0)[0][0]
    scans = [sensor_scan('roads', exact, session=s, pose=pose, azimuth_scale=0.2,
                         rng=np.random.default_rng(7))[0] for s in (0, 0, 1)]
    assert np.array_equal(scans[0], scans[1])
    assert not np.array_equal(scans[0], scans[2])
    both = np.concatenate([scans[0], scans[2]])
    shared = len(both) - len(np.unique(both, axis=0))
    assert shared > 0.5 * min(len(scans[0]), len(scans[2]))


def test_aerial_looks_down_from_altitude(tiny):
    out, layout = tiny
    seq = KittiSequence(layout['aerial']['root'], '00')
    lay, _ = build_scene('aerial', TINY, 0)
    above = seq.positions[:, 2] - lay.ground.height(seq.positions[:, 0], seq.positions[:, 1])
    assert above.min() > 35 and above.max() < 60
    roll, pitch = Rotation.from_matrix(seq.poses[:, :3, :3]).as_euler('ZYX', degrees=True)[:, [2, 1]].T
    assert np.abs(roll).max() < 10 and np.abs(pitch).max() < 10
    z = seq.points(0)[:, 2]
    assert -60 < np.median(z) < -35 and (z < 0).all()


def test_aerial_frames_aggregate_onto_the_ground(tiny):
    """The latest 10 frames merged in the sensor frame of the last one (datasets.base.aggregate) land on
    the terrain: poses and points are consistent. A 1 m pose error would lift them off it."""
    out, layout = tiny
    seq = KittiSequence(layout['aerial']['root'], '00')
    lay, _ = build_scene('aerial', TINY, 0)
    merged = aggregate(seq, 9, 10).astype(np.float64)
    assert len(merged) > 5 * len(seq.points(9))

    def on_ground(pose: np.ndarray) -> float:
        world = merged @ pose[:3, :3].T + pose[:3, 3]
        return float((np.abs(world[:, 2] - lay.ground.height(world[:, 0], world[:, 1])) < 0.15).mean())

    assert on_ground(seq.poses[9]) > 0.5
    lifted = seq.poses[9].copy()
    lifted[2, 3] += 1.0
    assert on_ground(lifted) < 0.1


def test_forest_is_handheld_and_roads_are_driven():
    def attitude_std(env: str) -> np.ndarray:
        poses, _ = session_trajectory(env, {'seed': 0}, 0)
        return Rotation.from_matrix(poses[:, :3, :3]).as_euler('ZYX', degrees=True)[:, 1:].std(0)

    assert (attitude_std('forest') > 3.0).all()
    assert (attitude_std('roads') < 1.5).all()


def _real_scans() -> list[Path]:
    """The six real KITTI scans of ../shared/data (kitti_real_scans and kitti_real_loop_pair)."""
    shared = os.environ.get('OCLPLACE_SHARED')
    base = (Path(shared) if shared else Path(__file__).resolve().parents[2] / 'shared') / 'data'
    return sorted(base.glob('kitti_real_scans/*.bin')) + sorted(base.glob('kitti_real_loop_pair/*/*.bin'))


REALISM_STATS = ('points', 'ground share', 'mean range m', 'share within 10 m', 'occupied voxels',
                 'non-zero BEV pixels')


def _scan_stats(points: np.ndarray) -> np.ndarray:
    """REALISM_STATS of one scan: points, share below z = -1.4 m (ground), mean and share within 10 m of the
    horizontal range (range profile), occupied 0.4 m voxels and the share of non-zero density pixels of the
    BEV image, both within the +-40 m BEV crop."""
    from models.bev import density_image
    r = np.hypot(points[:, 0], points[:, 1])
    crop = points[(np.abs(points[:, 0]) < 40) & (np.abs(points[:, 1]) < 40)]
    voxels = len(np.unique(np.floor(crop[:, :3] / 0.4).astype(np.int64), axis=0))
    return np.array([len(points), (points[:, 2] < -1.4).mean(), r.mean(), (r < 10).mean(), voxels,
                     (density_image(points) > 0).mean()])


def test_roads_sensor_and_scene_resemble_real_kitti_scans():
    """Twenty native-resolution roads scans spread over the train session against the six real KITTI scans:
    each statistic's mean within 15 % of the real scans' mean. (Ten were too few: on world v5 their mean of
    non-zero BEV pixels is 1.155 times the real one, with one frame at 1.46; twenty and thirty give 1.11.)"""
    files = _real_scans()
    if len(files) < 6:
        pytest.skip('the six real KITTI scans of ../shared/data are not beside the checkout')
    real = np.array([_scan_stats(np.fromfile(f, '<f4').reshape(-1, 4)) for f in files])
    assert real[:, 0].min() > 120000 and 0.45 < real[:, 1].min() < real[:, 1].max() < 0.61  # the READMEs'
    poses, _ = session_trajectory('roads', {'seed': 0}, 0)
    frames = np.linspace(0, len(poses) - 1, 20).astype(int)
    synthetic = np.array([_scan_stats(sensor_scan('roads', {'seed': 0}, frame=int(f))[0]) for f in frames])
    ratio = synthetic.mean(0) / real.mean(0)
    off = {name: round(float(q), 3) for name, q in zip(REALISM_STATS, ratio) if abs(q - 1) > 0.15}
    assert not off, f'synthetic / real mean outside 1 +- 0.15: {off}'


def test_a_new_generator_never_meets_the_caches_of_the_old_scans(tmp_path, monkeypatch):
    """GENERATOR_VERSION rewrites the world in place (same settings folder); the BEV entries must change with
    it, or the old scans' images would be read beside the new poses (the offline model's key: test_pipeline)."""
    from datasets.protocol import load_environments
    from utils.config import load_config
    cfg = load_config(['configs/debug.yaml'], [f'cache_dir={tmp_path}', 'progress=false'])
    load_environments(cfg, ['roads'], tests=False)
    before = sorted(p.name for p in (tmp_path / 'bev').iterdir())
    monkeypatch.setattr(world, 'GENERATOR_VERSION', world.GENERATOR_VERSION + 1)
    load_environments(cfg, ['roads'], tests=False)
    after = sorted(p.name for p in (tmp_path / 'bev').iterdir())
    assert before and set(before) < set(after)
    marker = json.loads((next((tmp_path / 'synthetic').iterdir()) / 'roads' / 'world.json').read_text())
    assert marker['version'] == world.GENERATOR_VERSION  # regenerated, not reused


def test_u_turns_are_arcs_that_odometry_can_follow():
    """A U-turn turns the heading by pi in steps of at most 10 degrees per frame towards the new lane, with
    frames no further apart than the spacing; before, the heading flipped between two frames."""
    from datasets.synthetic.route import Leg, Loop, SessionPlan, driven_path, frames_along
    theta = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    loop = Loop(100.0 * np.stack([np.cos(theta), np.sin(theta)], 1))  # a circle of 628 m
    plan = SessionPlan(0.0, (Leg(0.1, 1, -1.5), Leg(0.1, -1, -1.5)))
    pos, heading, _ = frames_along(*driven_path(loop, plan, np.random.default_rng(0)), 2.0)
    steps = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert np.degrees(np.abs(np.diff(heading))).max() <= 10.0 + 1e-6 and steps.max() <= 2.0 + 1e-6
    turn = np.flatnonzero(np.abs(np.diff(heading)) > np.radians(3.0))  # the circle turns 1.15 deg per frame
    assert 17 <= len(turn) <= 20  # 180 degrees in 10 degree steps
    assert heading[-1] - heading[0] == pytest.approx(np.pi, abs=0.1)  # back along the loop, facing back
    radius = np.linalg.norm(pos, axis=1)
    assert radius[0] == pytest.approx(101.5, abs=0.01) and radius[-1] == pytest.approx(98.5, abs=0.01)


def test_odometry_scans_lie_between_two_saved_frames():
    from datasets.synthetic import odometry_scans
    poses, times = session_trajectory('roads', TINY, 0)
    assert odometry_scans('roads', TINY, 0, 0, 4) == [] and odometry_scans('roads', TINY, 0, 3, 1) == []
    between = odometry_scans('roads', TINY, 0, 3, 4)
    assert len(between) == 3
    stamps = [t for _, t in between]
    assert times[2] < stamps[0] < stamps[1] < stamps[2] < times[3]
    np.testing.assert_allclose(np.diff([times[2], *stamps, times[3]]), (times[3] - times[2]) / 4, rtol=1e-9)
    assert all(p.dtype == np.float32 and p.shape[1] == 4 and len(p) > 100 for p, _ in between)
    # the middle scan was cast from halfway between the two frames: placed there, it lies on their geometry
    mid = poses[2].copy()
    mid[:3, 3] = poses[2:4, :3, 3].mean(0)
    world_pts = lambda pts, pose: pts[:, :3] @ pose[:3, :3].T + pose[:3, 3]  # noqa: E731
    tree = cKDTree(np.concatenate([world_pts(sensor_scan('roads', TINY, 0, f, azimuth_scale=0.2)[0], poses[f])
                                   for f in (2, 3)]))
    off = mid.copy()
    off[:3, 3] += mid[:3, :3] @ np.array([0.0, 1.5, 0.0])  # 1.5 m to the side
    near, wrong = (np.median(tree.query(world_pts(between[1][0], p))[0]) for p in (mid, off))
    assert near < 0.5 * wrong, (near, wrong)
    again = odometry_scans('roads', TINY, 0, 3, 4)
    assert all(np.array_equal(a, b) for (a, _), (b, _) in zip(between, again))  # seeded per frame and substep
    with pytest.raises(ValueError, match='substeps must be >= 1'):
        odometry_scans('roads', TINY, 0, 3, 0)
