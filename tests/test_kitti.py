"""KITTI odometry loader and writer (datasets/kitti.py) on native-format fixtures (tests/fixtures_native.py)."""
from __future__ import annotations

import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datasets.base import DatasetError
from datasets.kitti import KITTI_P_04_10, KITTI_TR_00, KITTI_TR_04_10, KittiSequence, write_sequence


def _random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.uniform(-300, 300, (n, 3))
    return poses


def _write(root: Path, seq: str, n: int = 3, tr: np.ndarray = KITTI_TR_00, seed: int = 0, **kw):
    rng = np.random.default_rng(seed)
    scans = [rng.normal(0, 20, (int(rng.integers(5, 50)), 4)).astype(np.float32) for _ in range(n)]
    poses = _random_poses(n, rng)
    times = np.cumsum(rng.uniform(0.09, 0.11, n))
    write_sequence(root, seq, scans, poses, times, tr=tr, **kw)
    return scans, poses, times


def test_round_trip_recovers_points_poses_and_times(tmp_path):
    scans, poses, times = _write(tmp_path, '00', n=4)
    seq = KittiSequence(tmp_path, '00')
    assert len(seq) == 4 and seq.name == f'{tmp_path.name}/00'
    for i, scan in enumerate(scans):
        assert np.array_equal(seq.points(i), scan)
    np.testing.assert_allclose(seq.poses, poses, rtol=0, atol=1e-9)
    np.testing.assert_allclose(seq.positions, poses[:, :3, 3], rtol=0, atol=1e-9)
    np.testing.assert_allclose(seq.times, times, rtol=1e-9)
    assert (tmp_path / 'sequences/00/calib.txt').read_text().splitlines()[0].startswith('P0: 7.188560000000e+02')


def test_poses_file_is_in_the_camera_frame(tmp_path):
    # A LiDAR moving 1 m forward (x) moves the camera 1 m along its optical axis z: Tr row 3 is ~(1, 0, 0).
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, 0, 3] = 1.0
    write_sequence(tmp_path, '00', [np.zeros((1, 4), np.float32)] * 2, poses, np.array([0.0, 0.1]))
    cam = np.loadtxt(tmp_path / 'poses/00.txt').reshape(2, 3, 4)
    np.testing.assert_allclose(cam[0], np.eye(4)[:3], atol=1e-12)
    np.testing.assert_allclose(cam[1, :, 3], KITTI_TR_00[:, 0], atol=1e-12)
    assert cam[1, 2, 3] > 0.9999


def test_each_sequence_uses_its_own_calibration(tmp_path):
    _, poses00, _ = _write(tmp_path, '00', seed=1)
    _, poses08, _ = _write(tmp_path, '08', tr=KITTI_TR_04_10, seed=2, projections=KITTI_P_04_10)
    np.testing.assert_allclose(KittiSequence(tmp_path, '00').poses, poses00, atol=1e-9)
    np.testing.assert_allclose(KittiSequence(tmp_path, 8).poses, poses08, atol=1e-9)
    # Decoding 08 with the 00 calibration would be wrong by far more than the tolerance.
    cam = np.loadtxt(tmp_path / 'poses/08.txt').reshape(-1, 3, 4)
    tr00 = np.vstack([KITTI_TR_00, [0, 0, 0, 1]])
    wrong = np.linalg.inv(tr00) @ np.concatenate([cam, np.tile([[[0, 0, 0, 1.]]], (len(cam), 1, 1))], 1) @ tr00
    assert np.abs(wrong - poses08).max() > 1e-3


def test_non_finite_points_are_dropped_and_counted_and_empty_scans_kept(tmp_path):
    scan = np.array([[1, 2, 3, 0.5], [np.nan, 0, 0, 0], [4, 5, 6, 0.1], [0, np.inf, 0, 0]], np.float32)
    write_sequence(tmp_path, '00', [scan, np.zeros((0, 4), np.float32)], np.tile(np.eye(4), (2, 1, 1)),
                   np.array([0.0, 0.1]))
    seq = KittiSequence(tmp_path, '00')
    assert np.array_equal(seq.points(0), scan[[0, 2]])
    assert seq.dropped_nonfinite[0] == 2
    assert seq.points(1).shape == (0, 4)
    with pytest.raises(IndexError):
        seq.points(2)


def test_size_not_multiple_of_16_names_the_file(tmp_path):
    _write(tmp_path, '00')
    path = tmp_path / 'sequences/00/velodyne/000001.bin'
    path.write_bytes(path.read_bytes() + b'\0')
    seq = KittiSequence(tmp_path, '00')
    with pytest.raises(DatasetError, match='000001.bin'):
        seq.points(1)


@pytest.mark.parametrize('victim', ['sequences/00', 'sequences/00/velodyne', 'sequences/00/calib.txt',
                                    'sequences/00/times.txt', 'poses/00.txt'])
def test_missing_folder_or_file_is_named(tmp_path, victim):
    _write(tmp_path, '00')
    target = tmp_path / victim
    shutil.rmtree(target) if target.is_dir() else target.unlink()
    with pytest.raises(DatasetError, match=re.escape(victim)):
        KittiSequence(tmp_path, '00')


@pytest.mark.parametrize('kind, message', [('dangling_link', 'symbolic link to .*gone.bin, which does not exist'),
                                           ('folder', 'a folder, not a scan file')])
def test_scan_that_is_not_a_file_is_named(tmp_path, kind, message):
    _write(tmp_path, '00')
    scan = tmp_path / 'sequences' / '00' / 'velodyne' / '000001.bin'
    scan.unlink()
    if kind == 'dangling_link':
        scan.symlink_to(tmp_path / 'gone.bin')
    else:
        scan.mkdir()
    with pytest.raises(DatasetError, match=f'000001.bin: {message}'):
        KittiSequence(tmp_path, '00')


def test_gap_in_scan_numbers_is_named(tmp_path):
    _write(tmp_path, '00')
    (tmp_path / 'sequences/00/velodyne/000001.bin').unlink()
    with pytest.raises(DatasetError, match='000001.bin'):
        KittiSequence(tmp_path, '00')


@pytest.mark.parametrize('keep, expected', [(2, '2 poses but 3 scans.*fewer'), (4, '4 poses but 3 scans.*more')])
def test_pose_count_mismatch_says_which_counts(tmp_path, keep, expected):
    _write(tmp_path, '00')
    path = tmp_path / 'poses/00.txt'
    lines = path.read_text().splitlines()
    path.write_text('\n'.join((lines + lines)[:keep]) + '\n')
    with pytest.raises(DatasetError, match=f'00.txt: {expected}'):
        KittiSequence(tmp_path, '00')


@pytest.mark.parametrize('bad', ['1 2 3 4 5 6 7 8 9 10 11', '1 2 3 4 5 6 7 8 9 10 11 x', '1 2 3 4 5 6 7 8 9 10 11 nan'])
def test_malformed_pose_line_names_file_and_line(tmp_path, bad):
    _write(tmp_path, '00')
    path = tmp_path / 'poses/00.txt'
    lines = path.read_text().splitlines()
    lines[1] = bad
    path.write_text('\n'.join(lines) + '\n')
    with pytest.raises(DatasetError, match='00.txt line 2'):
        KittiSequence(tmp_path, '00')


@pytest.mark.parametrize('times', [[0.0, 0.2, 0.1], [0.0, 0.1, 0.1]])
def test_unsorted_or_duplicate_timestamps_name_the_line(tmp_path, times):
    _write(tmp_path, '00')
    (tmp_path / 'sequences/00/times.txt').write_text('\n'.join(map(str, times)) + '\n')
    with pytest.raises(DatasetError, match='times.txt line 3'):
        KittiSequence(tmp_path, '00')


def test_timestamp_count_mismatch(tmp_path):
    _write(tmp_path, '00')
    (tmp_path / 'sequences/00/times.txt').write_text('0.0\n0.1\n')
    with pytest.raises(DatasetError, match='times.txt: 2 timestamps but 3 scans'):
        KittiSequence(tmp_path, '00')


def test_missing_tr_names_calib(tmp_path):
    _write(tmp_path, '00')
    path = tmp_path / 'sequences/00/calib.txt'
    path.write_text('\n'.join(line for line in path.read_text().splitlines() if not line.startswith('Tr:')))
    with pytest.raises(DatasetError, match='calib.txt.*Tr'):
        KittiSequence(tmp_path, '00')


def _real_scans_dir() -> Path:
    shared = os.environ.get('OCLPLACE_SHARED')
    base = Path(shared) if shared else Path(__file__).resolve().parents[2] / 'shared'
    return base / 'data' / 'kitti_real_scans'


def test_real_kitti_scans_load_with_their_point_counts(tmp_path):
    src = _real_scans_dir()
    if not (src / '000000.bin').is_file():
        pytest.skip(f'real KITTI scans not found in {src}')
    seq_dir = tmp_path / 'sequences/00'
    (seq_dir / 'velodyne').mkdir(parents=True)
    for name in ('000000.bin', '000001.bin'):
        shutil.copy(src / name, seq_dir / 'velodyne' / name)
    (seq_dir / 'calib.txt').write_text('Tr: ' + ' '.join(map(str, KITTI_TR_00.ravel())) + '\n')
    (seq_dir / 'times.txt').write_text('0.000000e+00\n1.036224e-01\n')
    (tmp_path / 'poses').mkdir()
    (tmp_path / 'poses/00.txt').write_text('1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0.8\n')
    seq = KittiSequence(tmp_path, '00')
    assert [len(seq.points(i)) for i in range(2)] == [124668, 124605]
    assert seq.dropped_nonfinite == {0: 0, 1: 0}
    np.testing.assert_allclose(seq.poses[0], np.eye(4), atol=1e-12)
    # 0.8 m along the camera's optical axis is ~0.8 m forward for the LiDAR.
    np.testing.assert_allclose(seq.positions[1], 0.8 * KITTI_TR_00[2, :3], atol=1e-9)
