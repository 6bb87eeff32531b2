"""BotanicGarden loader on real ROS1 bags written with rosbags: PointCloud2 fields, header stamps, TUM GT."""
import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

from datasets.base import DatasetError
from datasets.botanic import BotanicSequence
from tests.fixtures_native import noetic_typestore, pointcloud2, write_bag, write_tum

SEQ = '1008_03'
T0_NS = 1_664_950_000_000_000_000
RECEIVE_DELAY_NS = 30_000_000  # bag time lags the header stamp, so using it would shift every pose
PC2 = 'sensor_msgs/msg/PointCloud2'
XYZIRT = np.dtype([('x', 'f4'), ('y', 'f4'), ('z', 'f4'), ('intensity', 'f4'), ('ring', 'u2'), ('time', 'f4')])


def cloud_records(k, n=4):
    recs = np.zeros(n, dtype=XYZIRT)
    recs['x'] = np.arange(n) + 0.25 + k
    recs['y'] = -1.5
    recs['z'] = 0.125 * np.arange(n)
    recs['intensity'] = 10.0 * np.arange(n)
    recs['ring'] = [0, 8, 1, 9][:n]
    recs['time'] = -0.1 + 0.025 * np.arange(n)  # relative to the scan END stamp
    return recs


def expected_points(k):
    recs = cloud_records(k)
    return np.column_stack([recs['x'], recs['y'], recs['z'], recs['intensity']])


def write_gt(root: Path, name: str = f'{SEQ}_gt_output.txt') -> Path:
    """10 Hz TUM from T0 - 50 ms to T0 + 350 ms: x = 10 m/s * (t - T0), yaw = 1 rad/s * (t - T0)."""
    t = T0_NS * 1e-9 + np.arange(-0.05, 0.36, 0.1)
    dt = t - T0_NS * 1e-9
    quat = np.column_stack([np.zeros(len(t)), np.zeros(len(t)), np.sin(dt / 2), np.cos(dt / 2)])
    return write_tum(root / name, t, np.column_stack([10 * dt, np.zeros(len(t)), np.ones(len(t))]), quat)


def make_botanic(root: Path, clouds=None) -> Path:
    """Scans at T0 + 100 ms k (k = 0..4); k = 4 is after the ground truth ends."""
    ts = noetic_typestore()
    stamps = [T0_NS + 100_000_000 * k for k in range(5)]
    clouds = clouds or [(s, pointcloud2(ts, s, cloud_records(k))) for k, s in enumerate(stamps)]
    write_bag(root / f'{SEQ}.bag', '/velodyne_points', PC2, [(s + RECEIVE_DELAY_NS, m) for s, m in clouds],
              extra_topic='/imu/data')
    write_gt(root)
    return root


def rz(a):
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])


@pytest.fixture
def bag_root(tmp_path):
    pytest.importorskip('rosbags')
    return make_botanic(tmp_path)


def test_points_read_back_from_fields(bag_root):
    seq = BotanicSequence(bag_root, SEQ)
    for i in range(len(seq)):
        np.testing.assert_array_equal(seq.points(i), expected_points(i))
    np.testing.assert_array_equal(seq.points(1), expected_points(1))  # random access after a sequential pass
    copy = pickle.loads(pickle.dumps(seq))  # as a spawned DataLoader worker gets it: the bag reopens lazily
    np.testing.assert_array_equal(copy.points(2), expected_points(2))
    seq.close()
    copy.close()


def test_header_stamp_end_of_scan_and_interpolated_poses(bag_root):
    seq = BotanicSequence(bag_root, SEQ)  # the GT file name is lower case: matched case-insensitively
    assert len(seq) == 4 and seq.skipped['outside_gt'] == 1
    np.testing.assert_allclose(seq.times, (T0_NS + 100_000_000 * np.arange(4)) * 1e-9, rtol=0, atol=1e-6)
    for i in range(4):  # header stamp T0 + 0.1 i: x = 1.0 i, yaw = 0.1 i (bag time would give x = 1.0 i + 0.3)
        # atol: float64 seconds near 1.7e9 resolve ~0.24 µs, i.e. ~2.4 µm at the fixture's 10 m/s.
        np.testing.assert_allclose(seq.poses[i][:3, 3], [1.0 * i, 0.0, 1.0], atol=1e-5)
        np.testing.assert_allclose(seq.poses[i][:3, :3], rz(0.1 * i), atol=1e-6)


def test_big_endian_padded_multirow_cloud(tmp_path):
    pytest.importorskip('rosbags')
    ts = noetic_typestore()
    fields = (('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('intensity', 16, 7), ('ring', 20, 4))  # 32-byte XYZIR
    clouds = [(T0_NS + 100_000_000 * k, pointcloud2(ts, T0_NS + 100_000_000 * k, cloud_records(k), fields=fields,
                                                   point_step=32, height=2, row_pad=6, big_endian=True))
              for k in range(4)]
    seq = BotanicSequence(make_botanic(tmp_path, clouds), SEQ)
    np.testing.assert_array_equal(seq.points(2), expected_points(2))


def test_empty_duplicate_unsorted_and_nonfinite(tmp_path):
    pytest.importorskip('rosbags')
    ts = noetic_typestore()
    s = [T0_NS + 100_000_000 * k for k in range(4)]
    bad = cloud_records(1)
    bad['z'][0] = np.nan
    clouds = [(s[2], pointcloud2(ts, s[2], cloud_records(2))),  # header stamps out of bag order
              (s[0], pointcloud2(ts, s[0], cloud_records(0))),
              (s[1], pointcloud2(ts, s[1], bad)),
              (s[1], pointcloud2(ts, s[1], cloud_records(9))),  # repeats the stamp of s[1]: skipped
              (s[3], pointcloud2(ts, s[3], cloud_records(3)[:0]))]  # no points: skipped
    seq = BotanicSequence(make_botanic(tmp_path, clouds), SEQ)
    assert seq.skipped['duplicate_stamp'] == 1 and seq.skipped['empty'] == 1
    np.testing.assert_allclose(seq.times, np.array(s[:3]) * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(seq.points(0)[:, 0], cloud_records(0)['x'])
    assert len(seq.points(1)) == 3 and sum(seq.dropped_nonfinite.values()) == 1


@pytest.mark.parametrize('case, message', [
    ('no_topic', r'\[/velodyne_points\]: topic not in bag \(topics: /imu/data, /points\)'),
    ('no_bag', r'no file matching 1008_03\(_\\d\+\)\?\\.bag'),
    ('no_gt', 'no file matching 1008_03_gt_output'),
    ('short_data', 'PointCloud2 data has 87 bytes'),
    ('not_a_bag', r'1008_03.bag \[/velodyne_points\]: cannot read bag'),
    ('random_bytes', r'1008_03.bag \[/velodyne_points\]: cannot read bag'),  # rosbags: UnicodeDecodeError
    ('cut_short', r'1008_03.bag \[/velodyne_points\]: (cannot read|corrupt) bag'),
])
def test_bad_input_names_the_file(tmp_path, case, message):
    pytest.importorskip('rosbags')
    ts = noetic_typestore()
    make_botanic(tmp_path)
    bag = tmp_path / f'{SEQ}.bag'
    if case == 'no_topic':
        bag.unlink()
        write_bag(bag, '/points', PC2, [(T0_NS, pointcloud2(ts, T0_NS, cloud_records(0)))], extra_topic='/imu/data')
    elif case == 'no_bag':
        bag.unlink()
    elif case == 'no_gt':
        (tmp_path / f'{SEQ}_gt_output.txt').unlink()
    elif case == 'short_data':
        msg = pointcloud2(ts, T0_NS, cloud_records(0))
        msg.data = msg.data[:-1]
        bag.unlink()
        write_bag(bag, '/velodyne_points', PC2, [(T0_NS, msg)])
    elif case == 'not_a_bag':
        bag.write_bytes(b'#ROSBAG V2.0\n' + bytes(64))
    elif case == 'random_bytes':
        bag.write_bytes(np.random.default_rng(0).integers(0, 256, 3000, dtype=np.uint8).tobytes())
    elif case == 'cut_short':
        data = bag.read_bytes()
        bag.write_bytes(data[:len(data) // 2])
    with pytest.raises(DatasetError, match=message) as err:
        BotanicSequence(tmp_path, SEQ).points(0)
    assert '\n' not in str(err.value)


def test_missing_rosbags_gives_install_hint(tmp_path, monkeypatch):
    (tmp_path / f'{SEQ}.bag').write_bytes(b'')
    write_gt(tmp_path, f'{SEQ}_GT_output.txt')
    monkeypatch.setitem(sys.modules, 'rosbags', None)
    with pytest.raises(DatasetError, match=r'pip install rosbags \(needed for BotanicGarden/MARS-LVIG bags\)'):
        BotanicSequence(tmp_path, SEQ)
