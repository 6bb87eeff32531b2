"""NCLT loader on tiny native-format fixtures: <u2 decoding, z-up flip, Euler order, matching, bad input."""
from pathlib import Path

import numpy as np
import pytest

from datasets.base import DatasetError
from datasets.nclt import NcltSequence
from tests.fixtures_native import NCLT_RECORD, records, write_binary, write_nclt_groundtruth

DATE = '2013-02-23'
BASE_US = 1361620000000000
F = np.diag([1.0, -1.0, -1.0, 1.0])


def rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def gt_rows():
    """36 rows at 100 Hz from BASE+50 ms, row j at (j, 2j, -0.5j) m, roll/pitch/yaw (0.01j, 0.02j, 0.05j) rad,
    preceded by a NaN row at BASE that would otherwise stretch the span over scan 0."""
    j = np.arange(36.0)
    rows = np.column_stack([BASE_US + 50_000 + 10_000 * j, j, 2 * j, -0.5 * j, 0.01 * j, 0.02 * j, 0.05 * j])
    nan_row = [BASE_US, np.nan, 0, 0, 0, 0, 0]
    return np.vstack([nan_row, rows])


def scan_records(k):
    """Point A at raw (40000, 20000, 20000) = (+100, 0, 0) m; point B = body (1, 2, 3) m + k cm in x."""
    return records(NCLT_RECORD, x=[40000, 20200 + 2 * k], y=[20000, 20400], z=[20000, 20600],
                   intensity=[7, 200], laser_id=[3, 31])


def make_nclt(root: Path, scan_dir: Path | None = None, gt_path: Path | None = None) -> Path:
    """Scans k = 0..5 at BASE + 100 ms k + 3 ms: 1..3 fall inside the GT span (50..400 ms), 0 and 4, 5 do not."""
    scan_dir = scan_dir or root / DATE / 'velodyne_sync'
    for k in range(6):
        write_binary(scan_dir / f'{BASE_US + 100_000 * k + 3000}.bin', scan_records(k))
    write_nclt_groundtruth(gt_path or root / 'ground_truth' / f'groundtruth_{DATE}.csv', gt_rows())
    return root


def test_points_decode_unsigned_and_flip_to_z_up(tmp_path):
    seq = NcltSequence(make_nclt(tmp_path), DATE)
    pts = seq.points(0)  # scan k = 1
    assert NCLT_RECORD.itemsize == 8
    assert pts.dtype == np.float32 and pts.shape == (2, 4)
    # raw 40000 -> +100 m (an int16 read would give -227.68 m); y, z flipped, 5 mm steps exact in float32.
    np.testing.assert_allclose(pts[0], [100.0, 0.0, 0.0, 7.0], atol=1e-5)
    np.testing.assert_allclose(pts[1], [1.01, -2.0, -3.0, 200.0], atol=1e-5)


def test_span_nan_rows_and_nearest_matching(tmp_path):
    seq = NcltSequence(make_nclt(tmp_path), DATE)
    assert len(seq) == 3 and seq.name == f'nclt/{DATE}'
    np.testing.assert_array_equal(seq.times, (BASE_US + 100_000 * np.arange(1, 4) + 3000) * 1e-6)
    assert seq.skipped == {'nonfinite_gt_rows': 1, 'outside_gt': 3, 'empty': 0}
    for i, k in enumerate(range(1, 4)):
        j = 10 * k - 5  # nearest GT row: 3 ms away (row j sits at 50 ms + 10 ms j)
        t = np.eye(4)
        t[:3, :3] = rz(0.05 * j) @ ry(0.02 * j) @ rx(0.01 * j)
        t[:3, 3] = [j, 2 * j, -0.5 * j]
        np.testing.assert_allclose(seq.poses[i], F @ t @ F, atol=1e-12)
        assert seq.poses[i][2, 3] == pytest.approx(0.5 * j)  # NED z down -> z up


def test_pure_yaw_turns_forward_to_east(tmp_path):
    """yaw = +90 deg in NED faces east; in the flipped north-west-up world east is -y."""
    make_nclt(tmp_path)
    rows = gt_rows()
    rows[1:, 1:] = [5.0, 0.0, 0.0, 0.0, 0.0, np.pi / 2]
    write_nclt_groundtruth(tmp_path / 'ground_truth' / f'groundtruth_{DATE}.csv', rows)
    seq = NcltSequence(tmp_path, DATE)
    ahead = seq.poses[0] @ [1.0, 0.0, 0.0, 1.0]
    np.testing.assert_allclose(ahead[:3], [5.0, -1.0, 0.0], atol=1e-12)
    left = seq.poses[0] @ [0.0, 1.0, 0.0, 1.0]  # robot's left (loader frame +y) is north when facing east
    np.testing.assert_allclose(left[:3], [6.0, 0.0, 0.0], atol=1e-12)


def test_download_layout_and_origin(tmp_path):
    make_nclt(tmp_path, scan_dir=tmp_path / 'velodyne_data' / DATE / 'velodyne_sync',
              gt_path=tmp_path / f'groundtruth_{DATE}.csv')
    seq = NcltSequence(tmp_path, DATE, origin_m=np.array([5.0, -10.0, 2.5]))
    np.testing.assert_allclose(seq.poses[0][:3, 3], [5.0 - 5.0, -10.0 + 10.0, 2.5 - 2.5], atol=1e-12)


def test_empty_scan_is_skipped(tmp_path):
    make_nclt(tmp_path)
    (tmp_path / DATE / 'velodyne_sync' / f'{BASE_US + 250_000}.bin').write_bytes(b'')
    seq = NcltSequence(tmp_path, DATE)
    assert len(seq) == 3 and seq.skipped['empty'] == 1


@pytest.mark.parametrize('case, message', [
    ('no_scans_dir', 'velodyne_sync: not found'),
    ('no_gt', f'groundtruth_{DATE}.csv: not found'),
    ('truncated', '9 bytes is not a multiple of the 8-byte record'),
    ('bad_name', 'scan.bin: scan file name is not a microsecond stamp'),
    ('same_stamp', f'{BASE_US + 103_000}.bin: same stamp as 0{BASE_US + 103_000}.bin'),  # name order
    ('short_row', 'line 3: expected 7 values, got 6'),
    ('unsorted', 'line 5: time'),
    ('no_overlap', 'no scan lies within the ground-truth span'),
    ('dangling_link', f'{BASE_US + 150_000}.bin: symbolic link to .*gone.bin, which does not exist'),
    ('folder', f'{BASE_US + 150_000}.bin: a folder, not a scan file'),
])
def test_bad_input_names_the_file(tmp_path, case, message):
    make_nclt(tmp_path)
    scans, gt = tmp_path / DATE / 'velodyne_sync', tmp_path / 'ground_truth' / f'groundtruth_{DATE}.csv'
    lines = gt.read_text().splitlines()
    if case == 'no_scans_dir':
        for p in scans.iterdir():
            p.unlink()
        scans.rmdir()
    elif case == 'no_gt':
        gt.unlink()
    elif case == 'truncated':
        (scans / f'{BASE_US + 150_000}.bin').write_bytes(bytes(9))
    elif case == 'dangling_link':
        (scans / f'{BASE_US + 150_000}.bin').symlink_to(tmp_path / 'gone.bin')
    elif case == 'folder':
        (scans / f'{BASE_US + 150_000}.bin').mkdir()
    elif case == 'bad_name':
        (scans / 'scan.bin').write_bytes(bytes(8))
    elif case == 'same_stamp':
        (scans / f'0{BASE_US + 103_000}.bin').write_bytes(bytes(8))
    elif case == 'short_row':
        lines[2] = lines[2].rsplit(',', 1)[0]
        gt.write_text('\n'.join(lines))
    elif case == 'unsorted':
        lines[3], lines[4] = lines[4], lines[3]
        gt.write_text('\n'.join(lines))
    elif case == 'no_overlap':
        rows = gt_rows()
        rows[:, 0] += 10_000_000
        write_nclt_groundtruth(gt, rows)
    with pytest.raises(DatasetError, match=message) as err:
        NcltSequence(tmp_path, DATE)
    assert '\n' not in str(err.value)
