"""Wild-Places loader on tiny native fixtures: v3 .bin and v1/v2 .pcd submaps, both CSV time columns, stems."""
import sys
from pathlib import Path

import numpy as np
import pytest

from datasets.base import DatasetError
from datasets.wildplaces import WildPlacesSequence
from tests.fixtures_native import WILDPLACES_RECORD, records, write_binary, write_pcd, write_wildplaces_csv

# Stems of unequal length on purpose: sorted as strings '1000.25' < '999.5', as numbers 999.5 < 1000.25.
STEMS = ['999.5', '1000.25', '1001.000001']
YAW90 = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]


def cloud(k):
    return np.array([[1.0 + k, -2.0, 0.5, 0.25], [np.nan, 0.0, 0.0, 1.0], [3.0, 4.0, -1.5, 0.75]], dtype=np.float32)


def poses_xyz(k):
    return np.column_stack([100.0 + 10 * np.asarray(k), 200.5 * np.ones(len(k)), np.zeros(len(k))])


def write_csv(path: Path, time_column: str, stems: list[str], xyz_offset: float = 0.0) -> Path:
    k = np.arange(len(stems))
    return write_wildplaces_csv(path, time_column, stems, poses_xyz(k) + xyz_offset, np.tile(YAW90, (len(k), 1)))


def make_v3(root: Path, sequence: str = 'V-01') -> Path:
    """Clouds for STEMS plus one cloud without a CSV row; CSV rows for STEMS, a NaN row and a row without cloud."""
    folder = root / sequence
    for k, stem in enumerate(STEMS + ['1002.5']):
        c = cloud(k)
        write_binary(folder / 'Clouds_downsampled' / f'{stem}.bin',
                     records(WILDPLACES_RECORD, x=c[:, 0], y=c[:, 1], z=c[:, 2], intensity=c[:, 3]))
    path = write_csv(folder / 'submap_poses.csv', '%time', STEMS + ['1003.0', '1004.0'])
    lines = path.read_text().splitlines()
    lines[4] = lines[4].replace(lines[4].split(',')[1], 'nan', 1)  # row 1003.0 becomes NaN
    path.write_text('\n'.join(lines) + '\n')
    return root


def test_v3_bin_points_stem_matching_and_poses(tmp_path):
    assert WILDPLACES_RECORD.itemsize == 16
    seq = WildPlacesSequence(make_v3(tmp_path), 'V-01')
    assert len(seq) == 3 and seq.name == 'wildplaces/V-01'
    assert seq.skipped == {'nonfinite_gt_rows': 1, 'no_pose': 1, 'pose_without_cloud': 1, 'empty': 0}
    np.testing.assert_array_equal(seq.times, [999.5, 1000.25, 1001.000001])
    np.testing.assert_allclose(seq.poses[:, :3, 3], poses_xyz([0, 1, 2]))  # row k belongs to stem k
    np.testing.assert_allclose(seq.poses[0][:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)  # qw last
    pts = seq.points(1)
    np.testing.assert_array_equal(pts, cloud(1)[[0, 2]])  # NaN point dropped
    assert pts.dtype == np.float32 and sum(seq.dropped_nonfinite.values()) == 1
    # what np.loadtxt takes is no extra value to the column count: a delimiter ending a row, a '#' comment
    csv = tmp_path / 'V-01' / 'submap_poses.csv'
    lines = csv.read_text().splitlines()
    lines[1], lines[2] = lines[1] + ',', lines[2] + '  # checked by hand'
    csv.write_text('\n'.join(lines) + '\n')
    np.testing.assert_array_equal(WildPlacesSequence(tmp_path, 'V-01').poses, seq.poses)


def test_a_submap_in_world_coordinates_is_refused(tmp_path):
    """Submaps are local (module docstring); one stored in UTM coordinates would crop to an empty BEV."""
    seq = WildPlacesSequence(make_v3(tmp_path), 'V-01')
    c = cloud(1) + np.array([519786.7, 6943613.5, 2.9, 0.0], np.float32)  # V-01's origin in UTM zone 56
    write_binary(tmp_path / 'V-01' / 'Clouds_downsampled' / '1000.25.bin',
                 records(WILDPLACES_RECORD, x=c[:, 0], y=c[:, 1], z=c[:, 2], intensity=c[:, 3]))
    with pytest.raises(DatasetError, match=r'1000.25.bin: every point lies over 150 m from the origin '
                                           r'horizontally \(nearest 69\d{5} m\): not a submap in its local frame'):
        seq.points(1)
    assert len(seq.points(0)) == 2  # the local submaps beside it still read


def test_v1_pcd_layout_timestamp_column_and_preferred_csv(tmp_path):
    pytest.importorskip('pypcd4')
    folder = tmp_path / 'Karawatha' / 'K-04'
    for k, stem in enumerate(STEMS):
        write_pcd(folder / 'Clouds_downsampled' / f'{stem}.pcd', cloud(k)[[0, 2]])
    write_csv(folder / 'poses_aligned.csv', 'timestamp', STEMS)
    write_csv(folder / 'submap_poses.csv', '%time', STEMS, xyz_offset=1000.0)
    seq = WildPlacesSequence(tmp_path, 'K-04')
    np.testing.assert_array_equal(seq.points(2), cloud(2)[[0, 2]])
    np.testing.assert_allclose(seq.poses[:, :3, 3], poses_xyz([0, 1, 2]))  # poses_aligned.csv preferred
    other = WildPlacesSequence(tmp_path, 'K-04', poses_file='submap_poses.csv', origin_m=np.array([1100.0, 0, 0]))
    np.testing.assert_allclose(other.poses[:, 0, 3], [0.0, 10.0, 20.0])


def test_empty_cloud_is_skipped(tmp_path):
    make_v3(tmp_path)
    (tmp_path / 'V-01' / 'Clouds_downsampled' / '1000.25.bin').write_bytes(b'')
    seq = WildPlacesSequence(tmp_path, 'V-01')
    assert seq.skipped['empty'] == 1
    np.testing.assert_array_equal(seq.times, [999.5, 1001.000001])
    np.testing.assert_allclose(seq.poses[:, 0, 3], [100.0, 120.0])


@pytest.mark.parametrize('case, message', [
    ('no_sequence', 'V-01: sequence folder not found'),
    ('no_clouds_dir', 'Clouds_downsampled: folder not found'),
    ('no_csv', 'poses_aligned.csv: pose file not found'),
    ('no_time_column', "line 1: header 'time,x,y,z,qx,qy,qz,qw' lacks %time or timestamp"),
    ('no_qw', "lacks qw"),
    ('duplicate_time', 'submap_poses.csv: line 3: time'),
    ('extra_column', 'submap_poses.csv: line 3: expected 8 values, got 9'),  # read by columns, still counted
    ('truncated', '1000.25.bin: 17 bytes is not a multiple of the 16-byte record'),
    ('no_match', 'no cloud matches a time in'),
    ('dangling_link', '1000.25.bin: symbolic link to .*gone.bin, which does not exist'),
])
def test_bad_input_names_the_file(tmp_path, case, message):
    make_v3(tmp_path)
    folder = tmp_path / 'V-01'
    csv = folder / 'submap_poses.csv'
    lines = csv.read_text().splitlines()
    if case == 'no_sequence':
        folder.rename(tmp_path / 'V-02')
    elif case == 'no_clouds_dir':
        (folder / 'Clouds_downsampled').rename(folder / 'clouds')
    elif case == 'no_csv':
        csv.unlink()
    elif case == 'no_time_column':
        lines[0] = lines[0].replace('%time', 'time')
    elif case == 'no_qw':
        lines[0] = lines[0].replace('qw', 'w')
    elif case == 'duplicate_time':
        lines[2] = lines[1]
    elif case == 'extra_column':
        lines[2] += ',99'
    elif case == 'truncated':
        (folder / 'Clouds_downsampled' / '1000.25.bin').write_bytes(bytes(17))
    elif case == 'dangling_link':
        cloud = folder / 'Clouds_downsampled' / '1000.25.bin'
        cloud.unlink()
        cloud.symlink_to(tmp_path / 'gone.bin')
    elif case == 'no_match':
        lines[1:] = [line.replace('.', '0.', 1) for line in lines[1:]]  # '999.5' -> '9990.5'
    if csv.exists():
        csv.write_text('\n'.join(lines) + '\n')
    with pytest.raises(DatasetError, match=message) as err:
        WildPlacesSequence(tmp_path, 'V-01')
    assert '\n' not in str(err.value)


def test_pcd_without_pypcd4_gives_install_hint(tmp_path, monkeypatch):
    folder = tmp_path / 'Venman' / 'V-04'
    (folder / 'Clouds_downsampled').mkdir(parents=True)
    (folder / 'Clouds_downsampled' / '999.5.pcd').write_bytes(b'')
    write_csv(folder / 'poses_aligned.csv', 'timestamp', STEMS)
    monkeypatch.setitem(sys.modules, 'pypcd4', None)
    with pytest.raises(DatasetError, match=r'pip install pypcd4 \(needed for Wild-Places v1/v2 .pcd submaps\)'):
        WildPlacesSequence(tmp_path, 'V-04')
