"""The real-data protocol end to end (paper Sec. V-A, V-D, Table I): KITTI -> NCLT -> HeLiPR -> BotanicGarden ->
Wild-Places -> MARS-LVIG from ONE data_root, exactly as a user runs it (`prepare.py`, then `run_ocl.py`, as
subprocesses with configs/debug.yaml and protocol=real).

The module fixture writes all six datasets in their native on-disk layouts (tests/fixtures_native.py writers, the
layouts and sequence names of configs/default.yaml `real:`). Every sequence is the same two-lap spiral: 8 scans
per lap, 1 s apart, so scan k + 8 revisits scan k from 1 m away (a positive and a revisit) while consecutive scans
are ~8 m apart (negatives). Each scan sees a fixed per-environment scene (ground and poles; roofs from 45 m up for
the UAV), moved into the sensor frame with that dataset's own conventions, so revisits look alike.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datasets.kitti import KITTI_P_00, KITTI_P_04_10, KITTI_TR_00, KITTI_TR_04_10, write_sequence
from tests.fixtures_native import (HELIPR_VELODYNE_RECORD, LIVOX_POINT, NCLT_RECORD, WILDPLACES_RECORD, custom_msg,
                                   noetic_typestore, pointcloud2, records, write_bag, write_binary,
                                   write_helipr_gt, write_nclt_groundtruth, write_pcd, write_tum,
                                   write_wildplaces_csv)

REPO = Path(__file__).resolve().parents[1]
ENVS = ['kitti', 'nclt', 'helipr', 'botanic', 'wildplaces', 'mars']
SEQUENCES = {  # environment -> (train, *tests), as configs/default.yaml names them
    'kitti': ['00', '02', '08'], 'nclt': ['2013-02-23', '2012-09-28', '2012-11-16'],
    'helipr': ['KAIST04', 'KAIST06'], 'botanic': ['1005_00', '1006_01', '1008_03'],
    'wildplaces': ['V-01', 'V-04', 'K-04'], 'mars': ['AMtown02', 'AMtown01']}
N_SCANS = 16
SCANS_PER_LAP = 8
SCAN_DT_S = 1.0
RADIUS_M, SPIRAL_M = 10.0, 2.0  # loop radius; growth over the sequence, so a revisit is 1 m off its first visit
GROUND_SENSOR_M, UAV_ALTITUDE_M = 1.8, 45.0
VISIBLE_M = 39.0                # scans keep points with |x|, |y| below this (the BEV crops at 40 m)
POINTS_PER_SCAN = {'mars': 400}  # Livox points are Python objects in the writer: fewer, and 10 scans aggregate
DEFAULT_POINTS = 1000
# Revisit queries per sequence: the 8 scans of lap 2 (1 m from lap 1) at the 5 m radius; MARS' 10 m radius
# adds scan 7, 8.0 m from scan 0 (45 deg apart at radii 10.875 m and 10 m) and 7 s after it.
REVISITS = {'mars': SCANS_PER_LAP + 1}
IMAGE_PX = 33                   # 2 * round(40 m / 2.5 m/px) + 1 with configs/debug.yaml bev.pixel_m
UTM_OFFSET_M = {'helipr': np.array([353000.0, 4026000.0, 30.0])}  # HeLiPR's global frame is UTM-like
# Short sequences: every scan kept, and a 1 s exclusion window so lap 2 can match lap 1 (8 s earlier).
OVERRIDES = [f'real.environments.{e}.{k}' for e in ENVS for k in ('subsample_m=0.0', 'eval.exclusion_s=1.0')]


# ==== the scene and the trajectory (world frame, z up, m) ====

def trajectory(t_s: np.ndarray, height_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions (T, 3) m and yaw (T,) rad (heading along the loop) at times t_s (s from the start)."""
    theta = 2 * np.pi * t_s / (SCANS_PER_LAP * SCAN_DT_S)
    r = RADIUS_M + SPIRAL_M * t_s / (N_SCANS * SCAN_DT_S)
    xyz = np.column_stack([r * np.cos(theta), r * np.sin(theta), np.full(len(t_s), height_m)])
    return xyz, theta + np.pi / 2


def yaw_poses(xyz: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(T, 4, 4) world <- sensor of level poses."""
    c, s = np.cos(yaw), np.sin(yaw)
    poses = np.tile(np.eye(4), (len(yaw), 1, 1))
    poses[:, 0, 0], poses[:, 0, 1], poses[:, 1, 0], poses[:, 1, 1] = c, -s, s, c
    poses[:, :3, 3] = xyz
    return poses


def yaw_quats(yaw: np.ndarray) -> np.ndarray:
    """(T, 4) scalar-last quaternions qx qy qz qw of rotations about z."""
    z = np.zeros(len(yaw))
    return np.column_stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)])


def scene(rng: np.random.Generator, aerial: bool) -> np.ndarray:
    """(P, 4) world points x, y, z, intensity: ground within 60 m plus 30 poles (ground) or 25 roofs (aerial)."""
    n_ground, n_obj = 4000, 2000
    ground = np.column_stack([rng.uniform(-60, 60, (n_ground, 2)), rng.normal(0.0, 0.05, n_ground)])
    which = rng.integers(0, 25 if aerial else 30, n_obj)
    centres = rng.uniform(-45, 45, (30, 2))
    if aerial:  # flat roofs of 4-15 m high, 6-12 m wide buildings
        half, height = rng.uniform(3, 6, 25), rng.uniform(4, 15, 25)
        xy = centres[which] + rng.uniform(-1, 1, (n_obj, 2)) * half[which, None]
        objects = np.column_stack([xy, height[which]])
    else:       # poles of 2-8 m
        top = rng.uniform(2, 8, 30)
        objects = np.column_stack([centres[which] + rng.normal(0, 0.2, (n_obj, 2)),
                                   rng.uniform(0, 1, n_obj) * top[which]])
    pts = np.vstack([ground, objects])
    return np.column_stack([pts, rng.uniform(0, 255, len(pts))])


def sensor_scans(world: np.ndarray, poses: np.ndarray, n_points: int, rng: np.random.Generator) -> list[np.ndarray]:
    """Per pose (4, 4) world <- sensor: the (n_points, 4) float32 scene points it sees, in the sensor frame."""
    scans = []
    for pose in poses:  # one scan per pose (16), vectorised over the points
        local = (world[:, :3] - pose[:3, 3]) @ pose[:3, :3]  # R^T (p - t) for row vectors
        seen = np.flatnonzero((np.abs(local[:, 0]) < VISIBLE_M) & (np.abs(local[:, 1]) < VISIBLE_M))
        pick = np.sort(rng.choice(seen, size=min(n_points, len(seen)), replace=False))
        scans.append(np.column_stack([local[pick], world[pick, 3]]).astype(np.float32))
    return scans


# ==== one writer per dataset, each in its native layout (module docstrings of datasets/<name>.py) ====
# writer(dataset folder, sequence, scans [(M, 4) float32 sensor frame], poses (N, 4, 4) world <- sensor,
#        t_s (N,) s since the first scan, t0_s: time of the first scan, s, a whole number)

def write_kitti(root: Path, seq: str, scans: list, poses: np.ndarray, t_s: np.ndarray, t0_s: float) -> None:
    day = (KITTI_TR_04_10, KITTI_P_04_10) if int(seq) >= 4 else (KITTI_TR_00, KITTI_P_00)  # 08: 2011_09_30
    write_sequence(root, seq, scans, poses, t0_s + t_s, tr=day[0], projections=day[1])


def write_nclt(root: Path, seq: str, scans: list, poses: np.ndarray, t_s: np.ndarray, t0_s: float) -> None:
    """Body frame x forward, y right, z down; NED ground truth: (x, y, z) -> (x, -y, -z), yaw -> -yaw."""
    utime = np.round((t0_s + t_s) * 1e6).astype(np.int64)
    for u, pts in zip(utime, scans):
        frd = pts[:, :3] * [1.0, -1.0, -1.0]
        raw = np.round((frd + 100.0) / 0.005).astype(np.uint16)  # metres = raw * 0.005 - 100
        write_binary(root / seq / 'velodyne_sync' / f'{u}.bin',
                     records(NCLT_RECORD, x=raw[:, 0], y=raw[:, 1], z=raw[:, 2], intensity=pts[:, 3].astype(np.uint8),
                             laser_id=np.arange(len(pts)) % 32))
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    xyz = poses[:, :3, 3]
    zeros = np.zeros(len(yaw))
    write_nclt_groundtruth(root / 'ground_truth' / f'groundtruth_{seq}.csv',
                           np.column_stack([utime, xyz[:, 0], -xyz[:, 1], -xyz[:, 2], zeros, zeros, -yaw]))


def write_helipr(root: Path, seq: str, scans: list, poses: np.ndarray, t_s: np.ndarray, t0_s: float) -> None:
    """ns-named scans matching global_Velodyne_gt.txt rows exactly; UTM-sized positions (float64 path)."""
    t_ns = int(t0_s) * 10 ** 9 + np.round(t_s * 1e9).astype(np.int64)
    for t, pts in zip(t_ns, scans):
        write_binary(root / seq / 'LiDAR' / 'Velodyne' / f'{t}.bin',
                     records(HELIPR_VELODYNE_RECORD, x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], intensity=pts[:, 3],
                             ring=np.arange(len(pts)) % 16, time=np.linspace(0.0, 0.099, len(pts))))
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    write_helipr_gt(root / seq / 'LiDAR_GT' / 'global_Velodyne_gt.txt', t_ns,
                    poses[:, :3, 3] + UTM_OFFSET_M['helipr'], yaw_quats(yaw))


def dense_ground_truth(t_s: np.ndarray, height_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """10 Hz TUM rows from 0.1 s before the first scan to 0.1 s after the last (bag loaders interpolate)."""
    t = np.arange(-1, int(round(t_s[-1] * 10)) + 2) * 0.1
    xyz, yaw = trajectory(t, height_m)
    return t, xyz, yaw_quats(yaw)


XYZIRT = np.dtype([('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4'), ('ring', 'u2'), ('time', 'f4')])


def write_botanic(root: Path, seq: str, scans: list, poses: np.ndarray, t_s: np.ndarray, t0_s: float) -> None:
    """<seq>.bag with /velodyne_points (header stamp = sweep end) and <seq>_GT_output.txt (1008_03: lower case)."""
    ts = noetic_typestore()
    stamps = int(t0_s) * 10 ** 9 + np.round(t_s * 1e9).astype(np.int64)
    msgs = []
    for s, pts in zip(stamps, scans):
        recs = records(XYZIRT, x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], intensity=pts[:, 3],
                       ring=np.arange(len(pts)) % 16, time=np.linspace(-0.1, 0.0, len(pts)))
        msgs.append((int(s) + 30_000_000, pointcloud2(ts, int(s), recs)))  # bag time lags the header stamp
    write_bag(root / f'{seq}.bag', '/velodyne_points', 'sensor_msgs/msg/PointCloud2', msgs, extra_topic='/imu/data')
    t, xyz, quat = dense_ground_truth(t_s, GROUND_SENSOR_M)
    gt_name = f'{seq}_gt_output.txt' if seq == '1008_03' else f'{seq}_GT_output.txt'
    write_tum(root / gt_name, int(t0_s) + t, xyz, quat)


def write_wildplaces(root: Path, seq: str, scans: list, poses: np.ndarray, t_s: np.ndarray, t0_s: float) -> None:
    """Venman: v3 (<root>/V-0X, .bin, submap_poses.csv '%time'); Karawatha: v1/v2 (<root>/Karawatha/K-0X, .pcd,
    poses_aligned.csv 'timestamp')."""
    times = [f'{int(t0_s) + t:.6f}' for t in t_s]
    yaw = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    if seq.startswith('K'):
        folder = root / 'Karawatha' / seq
        for name, pts in zip(times, scans):
            write_pcd(folder / 'Clouds_downsampled' / f'{name}.pcd', pts)
        write_wildplaces_csv(folder / 'poses_aligned.csv', 'timestamp', times, poses[:, :3, 3], yaw_quats(yaw))
        return
    folder = root / seq
    for name, pts in zip(times, scans):
        write_binary(folder / 'Clouds_downsampled' / f'{name}.bin',
                     records(WILDPLACES_RECORD, x=pts[:, 0], y=pts[:, 1], z=pts[:, 2], intensity=pts[:, 3]))
    write_wildplaces_csv(folder / 'submap_poses.csv', '%time', times, poses[:, :3, 3], yaw_quats(yaw))


# The Avia on the UAV looks down: its boresight x is the body's -z, its z the body's x (body = the level frame
# the scans are drawn in); columns are the body directions of Avia x, y, z.
AVIA_IN_BODY = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])


def write_mars(root: Path, seq: str, scans: list, poses: np.ndarray, t_s: np.ndarray, t0_s: float) -> None:
    """<seq>.bag with /livox/lidar CustomMsg (stamp = timebase, points in the Avia's own frame: ground along +x)
    and ground_truth/gt/<seq>gt.txt (the Avia's poses)."""
    from scipy.spatial.transform import Rotation
    ts = noetic_typestore(livox=True)
    stamps = int(t0_s) * 10 ** 9 + np.round(t_s * 1e9).astype(np.int64)
    msgs = []
    for s, pts in zip(stamps, scans):
        avia = pts[:, :3] @ AVIA_IN_BODY  # rows: (AVIA_IN_BODY^T p)^T, body -> Avia
        recs = records(LIVOX_POINT, offset_time=np.linspace(0, 99_000_000, len(pts)).astype(np.uint32),
                       x=avia[:, 0], y=avia[:, 1], z=avia[:, 2], reflectivity=pts[:, 3].astype(np.uint8),
                       tag=np.full(len(pts), 0x10), line=np.arange(len(pts)) % 6)
        msgs.append((int(s) + 20_000_000, custom_msg(ts, int(s), recs)))
    write_bag(root / f'{seq}.bag', '/livox/lidar', 'livox_ros_driver/msg/CustomMsg', msgs, livox=True,
              extra_topic='/livox/imu')
    t, xyz, quat = dense_ground_truth(t_s, UAV_ALTITUDE_M)
    avia_quat = (Rotation.from_quat(quat) * Rotation.from_matrix(AVIA_IN_BODY)).as_quat()  # world <- body <- Avia
    write_tum(root / 'ground_truth' / 'gt' / f'{seq}gt.txt', int(t0_s) + t, xyz, avia_quat)


WRITERS = {'kitti': write_kitti, 'nclt': write_nclt, 'helipr': write_helipr, 'botanic': write_botanic,
           'wildplaces': write_wildplaces, 'mars': write_mars}
START_S = {'nclt': 1_350_000_000.0, 'helipr': 1_690_000_000.0, 'botanic': 1_664_950_000.0,
           'wildplaces': 1_614_560_000.0, 'mars': 1_690_100_000.0}  # epoch of each dataset's first scan, s


def start_s(env: str, seq: str) -> float:
    """Time of a sequence's first scan, s: 0 for KITTI (times.txt counts from the sequence start), else the
    dataset epoch plus one day per sequence."""
    return 0.0 if env == 'kitti' else START_S[env] + 86_400.0 * SEQUENCES[env].index(seq)


def write_data_root(root: Path) -> Path:
    """All six datasets under root/<env> (configs/default.yaml real.environments.*.path)."""
    t_s = np.arange(N_SCANS) * SCAN_DT_S
    for e, name in enumerate(ENVS):
        aerial = name == 'mars'
        world = scene(np.random.default_rng([7, e]), aerial)
        xyz, yaw = trajectory(t_s, UAV_ALTITUDE_M if aerial else GROUND_SENSOR_M)
        poses = yaw_poses(xyz, yaw)
        for s, seq in enumerate(SEQUENCES[name]):
            n_points = POINTS_PER_SCAN.get(name, DEFAULT_POINTS)
            scans = sensor_scans(world, poses, n_points, np.random.default_rng([7, e, s]))
            WRITERS[name](root / name, seq, scans, poses, t_s, start_s(name, seq))
    return root


@pytest.fixture(scope='module')
def data_root(tmp_path_factory):
    pytest.importorskip('rosbags')
    pytest.importorskip('pypcd4')
    return write_data_root(tmp_path_factory.mktemp('data'))


@pytest.fixture(scope='module')
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp('cache')


def run(script: str, *args, check: bool = True) -> subprocess.CompletedProcess:
    cmd = [sys.executable, script, 'configs/debug.yaml', 'protocol=real', *map(str, args)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
    if check and res.returncode != 0:
        raise AssertionError(f'{cmd} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}')
    return res


def cache_entries(cache: Path) -> dict[str, tuple[int, int]]:
    """BEV cache entry name -> (mtime_ns of meta.json, of images.npy)."""
    return {p.name: ((p / 'meta.json').stat().st_mtime_ns, (p / 'images.npy').stat().st_mtime_ns)
            for p in sorted((cache / 'bev').iterdir())}


def test_prepare_builds_every_cache_once(data_root, cache):
    res = run('prepare.py', f'real.data_root={data_root}', f'cache_dir={cache}', *OVERRIDES)
    for name in ENVS:  # one line per environment, train sequence first, every scan kept
        expected = f'{name}: ' + ', '.join(f'{name}/{s} {N_SCANS} frames {IMAGE_PX}x{IMAGE_PX}'
                                           for s in SEQUENCES[name])
        assert expected in res.stdout.splitlines()
    first = cache_entries(cache)
    assert len(first) == sum(map(len, SEQUENCES.values())) == 16
    t_s = np.arange(N_SCANS) * SCAN_DT_S
    for entry in first:
        folder = cache / 'bev' / entry
        meta = json.loads((folder / 'meta.json').read_text())
        assert (meta['frames'], meta['scans'], meta['skipped_empty']) == (N_SCANS, N_SCANS, 0)
        images = np.load(folder / 'images.npy')
        assert images.shape == (N_SCANS, IMAGE_PX, IMAGE_PX) and (images.reshape(N_SCANS, -1).max(1) > 0).all()
        # each loader's frame conventions undone: the written trajectory and clock come back (m, s)
        env, seq = meta['name'].split('/')
        xyz, _ = trajectory(t_s, UAV_ALTITUDE_M if env == 'mars' else GROUND_SENSOR_M)
        np.testing.assert_allclose(np.load(folder / 'positions.npy'), xyz + UTM_OFFSET_M.get(env, 0.0), atol=1e-3)
        np.testing.assert_allclose(np.load(folder / 'times.npy'), start_s(env, seq) + t_s, rtol=0, atol=1e-5)
    again = run('prepare.py', f'real.data_root={data_root}', f'cache_dir={cache}', *OVERRIDES)
    assert again.stdout == res.stdout
    assert cache_entries(cache) == first  # nothing rebuilt, nothing added


def test_mars_points_come_back_in_the_level_frame_they_were_drawn_in(data_root):
    """The bag holds the Avia's own frame (boresight down); the loader's default mount turns it back into the
    UAV's level frame, where the scans were drawn and the height BEV expects the ground below."""
    from datasets.mars import MarsSequence
    e, seq_name = ENVS.index('mars'), SEQUENCES['mars'][0]
    t_s = np.arange(N_SCANS) * SCAN_DT_S
    xyz, yaw = trajectory(t_s, UAV_ALTITUDE_M)
    poses = yaw_poses(xyz, yaw)
    scans = sensor_scans(scene(np.random.default_rng([7, e]), True), poses, POINTS_PER_SCAN['mars'],
                         np.random.default_rng([7, e, 0]))  # as write_data_root drew them
    seq = MarsSequence(data_root / 'mars', seq_name)
    assert len(seq) == N_SCANS
    for i in (0, 7):
        np.testing.assert_allclose(seq.points(i)[:, :3], scans[i][:, :3], atol=1e-5)
    np.testing.assert_allclose(seq.poses[:, :3, :3], poses[:, :3, :3], atol=1e-6)  # world <- level body
    assert (seq.points(0)[:, 2] < -UAV_ALTITUDE_M + 25).mean() > 0.5  # most returns come from far below


def test_prepare_stats_count_the_revisits_the_evaluation_scores(data_root, cache, tmp_path):
    """`prepare.py --stats` reads poses only (no BEV cache) and counts the revisit queries exactly as the
    evaluation does (test_run_ocl_fills_the_six_by_six_matrix checks n_revisits of the same sequences)."""
    out = tmp_path / 'stats.json'
    res = run('prepare.py', '--stats', '--out', out, f'real.data_root={data_root}', f'cache_dir={tmp_path / "c"}',
              *OVERRIDES)
    record = json.loads(out.read_text())
    stats = record['environments']
    assert list(stats) == ENVS and not (tmp_path / 'c' / 'bev').exists()
    assert record['protocol'] == 'real' and f'real.data_root={data_root}' in record['args'] and record['git']
    assert len(record['key']) == 8  # prepare.stats_key: what the statistics depend on
    world = subprocess.run([sys.executable, 'tables.py', str(out), '--world'], cwd=REPO, capture_output=True,
                           text=True, check=True).stdout  # the record as the docs show it: the same table
    assert [line for line in world.splitlines() if line.startswith('| ')] == \
        [line for line in res.stdout.splitlines() if line.startswith('| ')]
    for env, s in stats.items():
        n_tests = len(SEQUENCES[env]) - 1
        assert s['revisit_queries'] == REVISITS.get(env, SCANS_PER_LAP) * n_tests, env
        assert s['train_frames'] == N_SCANS and s['stream_pairs'] <= N_SCANS - 1
        row = next(line for line in res.stdout.splitlines() if line.startswith(f'| {env} | {N_SCANS} |'))
        assert s['marginal'] == 0  # min_support 1 on the real data: the usual rule (the paper states none)
        assert row.endswith(f"| {s['min_support']} | {s['marginal']} |"), row


def test_run_ocl_fills_the_six_by_six_matrix(data_root, cache, tmp_path):
    run_dir = tmp_path / 'run'
    run('run_ocl.py', f'real.data_root={data_root}', f'cache_dir={cache}', f'run_dir={run_dir}',
        'method.name=oclplace', *OVERRIDES)
    offline = [json.loads(p.read_text()) for p in (cache / 'pretrained').glob('*/results.json')]
    # trained on its own on kitti/00: all 16 scans mine a tuple (the lap partner 1 m away is the positive,
    # the 14 others lie beyond the 7 m negative radius)
    assert [(r['env'], [e['tuples'] for e in r['epochs']]) for r in offline] == [('kitti', [N_SCANS])]
    results = json.loads((run_dir / 'results.json').read_text())
    assert results['envs'] == ENVS and results['protocol'] == 'real' and results['method'] == 'oclplace'
    assert results['config']['real']['data_root'] == str(data_root)
    f1 = np.asarray(results['f1'])
    assert f1.shape == (6, 6) and np.isfinite(f1).all() and ((0 <= f1) & (f1 <= 1)).all()
    assert (f1 > 0).any()  # real numbers, not an all-zero matrix
    assert not np.allclose(f1[1:], f1[0])  # the streams changed the model: online learning took place
    for row in results['evaluations']:
        for env in row:  # every test sequence keeps its 16 frames, and lap 2 revisits lap 1
            n_tests = len(SEQUENCES[env['env']]) - 1
            assert [s['n_frames'] for s in env['sequences']] == [N_SCANS] * n_tests
            assert [s['n_revisits'] for s in env['sequences']] == [REVISITS.get(env['env'], SCANS_PER_LAP)] * n_tests
    assert (run_dir / 'done').is_file()


@pytest.mark.parametrize('script', ['prepare.py', 'run_ocl.py'])
def test_missing_dataset_folder_is_one_line_naming_it(data_root, tmp_path, script):
    bad = tmp_path / 'data'
    bad.mkdir()
    (bad / 'kitti').symlink_to(data_root / 'kitti', target_is_directory=True)  # kitti opens, nclt is missing
    res = run(script, f'real.data_root={bad}', f'cache_dir={tmp_path / "cache"}', f'run_dir={tmp_path / "run"}',
              check=False)
    assert res.returncode != 0
    assert len(res.stderr.strip().splitlines()) == 1 and 'Traceback' not in res.stderr
    assert res.stderr.startswith('error: ') and str(bad / 'nclt') in res.stderr


def test_a_loader_version_bump_changes_the_offline_model_and_cache_keys(monkeypatch, tmp_path):
    """A loader fix (its class's version bumped) must not reuse the BEV images or offline model made by the
    old loader: both keys hold the versions of the loaders they read."""
    from datasets.kitti import KittiSequence
    from datasets.protocol import offline_model_settings
    from utils.config import config_hash, load_config
    cfg = load_config('configs/debug.yaml', ['protocol=real', f'real.data_root={tmp_path}'])
    before = offline_model_settings(cfg)
    assert before['data'] == {'root': str(tmp_path), 'loaders': {'kitti': KittiSequence.version}}
    monkeypatch.setattr(KittiSequence, 'version', KittiSequence.version + 1)
    assert config_hash(offline_model_settings(cfg)) != config_hash(before)
