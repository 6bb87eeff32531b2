"""MARS-LVIG loader on real ROS1 bags with livox_ros_driver/CustomMsg: raw 19-byte parser, TUM, aggregation."""
import pickle
from pathlib import Path

import numpy as np
import pytest

from datasets.base import DatasetError, aggregate
from datasets.cache import describe, skip_summary
from datasets.mars import MarsSequence
from tests.fixtures_native import (LIVOX_POINT, custom_msg, navsatfix, noetic_typestore, pointcloud2, quaternion_stamped,
                                   records, write_bag, write_bag_topics, write_tum)

SEQ = 'AMtown02'
T0_NS = 1_690_000_000_000_000_000
BAG_DELAY_NS = 20_000_000  # bag time lags header.stamp; using it would shift every pose by 0.2 m
CUSTOM_MSG = 'livox_ros_driver/msg/CustomMsg'
YAW90 = [0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)]
NADIR = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # body <- Avia: boresight x down, z forward


def frame_records(k):
    """Point 0 at (3, 0.5, 1) m in every frame; the others carry k so frames are told apart."""
    return records(LIVOX_POINT, offset_time=[0, 1000 + k, 2_000_000], x=[3.0, 10.5 + k, -4.25],
                   y=[0.5, 2.0, 7.0], z=[1.0, -30.0, 0.0], reflectivity=[255, 17, 0], tag=[0x10, 0x00, 0x22],
                   line=[0, 3, 5])


def write_gt(root: Path) -> Path:
    """10 Hz TUM from T0 - 50 ms: x = 10 m/s * (t - T0), constant yaw +90 deg (sensor x along world y)."""
    t = T0_NS * 1e-9 + np.arange(-0.05, 0.36, 0.1)
    xyz = np.column_stack([10 * (t - T0_NS * 1e-9), np.zeros(len(t)), np.full(len(t), 120.0)])
    return write_tum(root / 'ground_truth' / 'gt' / f'{SEQ}gt.txt', t, xyz, np.tile(YAW90, (len(t), 1)))


def make_mars(root: Path, frames=None) -> Path:
    """Frames at T0 + 100 ms k, k = 0..3, all inside the ground truth; another sequence's GT sits beside it."""
    ts = noetic_typestore(livox=True)
    frames = frames or [(T0_NS + 100_000_000 * k, custom_msg(ts, T0_NS + 100_000_000 * k, frame_records(k)))
                        for k in range(4)]
    write_bag(root / f'{SEQ}.bag', '/livox/lidar', CUSTOM_MSG, [(s + BAG_DELAY_NS, m) for s, m in frames],
              livox=True, extra_topic='/livox/imu')
    write_gt(root)
    write_tum(root / 'ground_truth' / 'gt' / 'AMtown01gt.txt', [0.0, 1.0], np.zeros((2, 3)), [YAW90, YAW90])
    return root


@pytest.fixture
def mars_root(tmp_path):
    pytest.importorskip('rosbags')
    return make_mars(tmp_path)


def test_bag_looks_like_the_driver_and_raw_parser_matches_rosbags(mars_root):
    from rosbags.highlevel import AnyReader

    seq = MarsSequence(mars_root, SEQ)
    with AnyReader([mars_root / f'{SEQ}.bag']) as reader:  # no typestore: types come from the bag itself
        conn = next(c for c in reader.connections if c.topic == '/livox/lidar')
        assert conn.digest == 'e4d6829bdfe657cb6c21a746c86b21a6'  # livox_ros_driver's CustomMsg MD5
        for i, (_, _, raw) in enumerate(reader.messages([conn])):
            msg = reader.deserialize(raw, conn.msgtype)
            fast = seq._topic.layout.sequence(raw, 'points')
            assert fast.dtype.itemsize == LIVOX_POINT.itemsize == 19
            for name in LIVOX_POINT.names:
                np.testing.assert_array_equal(fast[name], [getattr(p, name) for p in msg.points])
            expected = np.array([[p.x, p.y, p.z, p.reflectivity] for p in msg.points], dtype=np.float32)
            expected[:, :3] = expected[:, :3] @ NADIR.T  # into the body frame (default mount 'nadir')
            np.testing.assert_array_equal(seq.points(i), expected)
    copy = pickle.loads(pickle.dumps(seq))  # spawned workers: bag, connections and layout rebuilt lazily
    np.testing.assert_array_equal(copy.points(3), seq.points(3))


def test_header_stamps_and_interpolated_poses(mars_root):
    seq = MarsSequence(mars_root, SEQ)
    assert len(seq) == 4 and seq.name == f'mars/{SEQ}'
    np.testing.assert_allclose(seq.times, (T0_NS + 100_000_000 * np.arange(4)) * 1e-9, rtol=0, atol=1e-6)
    # Halfway between GT rows: x = 1.0 k (bag time would give 1.0 k + 0.2). atol: float64 s resolve ~0.24 µs.
    np.testing.assert_allclose(seq.poses[:, :3, 3], np.column_stack([np.arange(4.0), np.zeros(4), np.full(4, 120)]),
                               atol=1e-5)
    # TUM poses are the LiDAR's: the loader's body poses times the mount give them back (LiDAR x along world y)
    np.testing.assert_allclose(seq.poses[2][:3, :3] @ NADIR @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_tum_ground_truth_on_another_clock_takes_the_time_offset(mars_root):
    """time_offset_s (ground-truth clock - LiDAR clock) applies to a TUM file too: the same file written 7 s
    later on its own clock gives the same poses, on the LiDAR clock; without the offset no frame matches."""
    plain = MarsSequence(mars_root, SEQ)
    gt = mars_root / 'ground_truth' / 'gt' / f'{SEQ}gt.txt'
    rows = np.loadtxt(gt, comments='#')
    rows[:, 0] += 7.0
    write_tum(gt, rows[:, 0], rows[:, 1:4], rows[:, 4:])
    late = MarsSequence(mars_root, SEQ, time_offset_s=7.0)
    np.testing.assert_allclose(late.times, plain.times, rtol=0, atol=1e-9)
    np.testing.assert_allclose(late.poses, plain.poses, atol=1e-5)
    with pytest.raises(DatasetError, match=r'no frame lies within the ground-truth span of .*AMtown02gt.txt$'):
        MarsSequence(mars_root, SEQ)
    with pytest.raises(DatasetError, match=r'AMtown02gt.txt \(time_offset_s = -3.0 s: ground-truth clock - LiDAR'):
        MarsSequence(mars_root, SEQ, time_offset_s=-3.0)


def test_the_nadir_mount_puts_the_ground_below_the_uav_in_the_bev(tmp_path):
    """The Avia looks down: in its own frame the ground 120 m below lies at x = +120, outside the 40 m BEV
    crop. The default 'nadir' mount gives the body frame, ground at z = -120, so the BEV sees it; 'level'
    (no rotation) leaves the side view, and the image is empty."""
    pytest.importorskip('rosbags')
    from models.bev import bev_image
    ts = noetic_typestore(livox=True)
    grid = np.stack(np.meshgrid(np.linspace(-30, 30, 13), np.linspace(-30, 30, 13)), -1).reshape(-1, 2)
    ground = records(LIVOX_POINT, offset_time=np.zeros(len(grid), np.uint32), x=np.full(len(grid), 120.0),
                     y=grid[:, 0], z=grid[:, 1], reflectivity=np.zeros(len(grid), np.uint8),
                     tag=np.zeros(len(grid), np.uint8), line=np.zeros(len(grid), np.uint8))
    make_mars(tmp_path, [(T0_NS, custom_msg(ts, T0_NS, ground))])
    down = MarsSequence(tmp_path, SEQ).points(0)
    np.testing.assert_allclose(down[:, 2], -120.0)
    bev = dict(kind='density', range_m=40.0, z_range_m=200.0, voxel_m=0.4, pixel_m=0.4, cap=10)  # occupancy
    assert (bev_image(down[:, :3], **bev) > 0).any()
    side = MarsSequence(tmp_path, SEQ, lidar_in_body='level').points(0)
    assert not (bev_image(side[:, :3], **bev) > 0).any()
    with pytest.raises(DatasetError, match=r"lidar_in_body='up': expected one of 'nadir', 'nadir_z_aft', .*'level'"):
        MarsSequence(tmp_path, SEQ, lidar_in_body='up')
    with pytest.raises(DatasetError, match=r"lidar_in_body=\[\[1, 2\], \[3\]\]: expected one of"):
        MarsSequence(tmp_path, SEQ, lidar_in_body=[[1, 2], [3]])
    # the turned nadir mounts all look down; their tops face the nose, tail, left and right
    from datasets.mars import MOUNTS
    for name, top in [('nadir', [1, 0, 0]), ('nadir_z_aft', [-1, 0, 0]), ('nadir_z_left', [0, 1, 0]),
                      ('nadir_z_right', [0, -1, 0])]:
        np.testing.assert_allclose(MOUNTS[name][:3, :3] @ [[1, 0], [0, 0], [0, 1]], np.column_stack([[0, 0, -1], top]),
                                   atol=1e-12)
        assert np.isclose(np.linalg.det(MOUNTS[name][:3, :3]), 1.0)
    with pytest.raises(DatasetError, match='not a .4, 4. rigid transform'):
        MarsSequence(tmp_path, SEQ, lidar_in_body=2 * np.eye(4))


def test_aggregate_moves_earlier_frames_into_the_latest(mars_root):
    """Sensor y points to world -x and the UAV flies +1 m/frame along world x, so a point (3, 0.5, 1) seen in
    frame j appears at (3, 0.5 + (i - j), 1) in frame i."""
    seq = MarsSequence(mars_root, SEQ, lidar_in_body='level')  # the LiDAR frame itself: the sums below
    merged = aggregate(seq, 2, 10)  # only frames 0..2 exist up to i = 2: causal, no future frame
    assert merged.shape == (9, 3)
    np.testing.assert_allclose(merged[[0, 3, 6]], [[3.0, 2.5, 1.0], [3.0, 1.5, 1.0], [3.0, 0.5, 1.0]], atol=1e-4)
    np.testing.assert_allclose(aggregate(seq, 3, 2)[0], [3.0, 1.5, 1.0], atol=1e-4)  # window of 2: frame 2 first
    # the default body frame holds the same geometry, turned by the mount
    np.testing.assert_allclose(aggregate(MarsSequence(mars_root, SEQ), 2, 10), merged @ NADIR.T, atol=1e-4)


def test_empty_frame_and_nonfinite_points(tmp_path):
    pytest.importorskip('rosbags')
    ts = noetic_typestore(livox=True)
    bad = frame_records(1)
    bad['y'][2] = np.inf
    frames = [(T0_NS, custom_msg(ts, T0_NS, frame_records(0))),
              (T0_NS + 100_000_000, custom_msg(ts, T0_NS + 100_000_000, bad)),
              (T0_NS + 200_000_000, custom_msg(ts, T0_NS + 200_000_000, frame_records(2)[:0]))]
    seq = MarsSequence(make_mars(tmp_path, frames), SEQ)
    assert len(seq) == 2 and seq.skipped['empty'] == 1
    assert len(seq.points(1)) == 2 and sum(seq.dropped_nonfinite.values()) == 1
    assert seq.dropped_filtered[1] == 0  # the non-finite point is counted once


def test_points_of_no_laser_line_and_within_the_blind_range_are_dropped(tmp_path):
    """As FAST-LIVO2 preprocesses the Avia for MARS-LVIG: a line >= 6 is no laser of the Avia, and returns
    within 0.8 m of the sensor (the UAV itself) are dropped; the range is the sensor's, before the mount."""
    pytest.importorskip('rosbags')
    ts = noetic_typestore(livox=True)
    recs = records(LIVOX_POINT, offset_time=[0, 1, 2, 3, 4], x=[0.5, 3.0, 0.79, 0.81, -50.0],
                   y=[0.2, 0.5, 0.0, 0.0, 0.0], z=[0.1, 1.0, 0.0, 0.0, 0.0], reflectivity=[9, 255, 1, 2, 3],
                   tag=[0, 0, 0, 0, 0x22], line=[0, 6, 1, 5, 2])
    frames = [(T0_NS + 100_000_000 * k, custom_msg(ts, T0_NS + 100_000_000 * k, recs)) for k in range(2)]
    seq = MarsSequence(make_mars(tmp_path, frames), SEQ)
    pts = seq.points(0)
    assert pts[:, 3].tolist() == [2.0, 3.0] and seq.dropped_filtered == {0: 3}  # 0.5 m, line 6 and 0.79 m
    np.testing.assert_allclose(pts[:, :3], np.array([[0.81, 0.0, 0.0], [-50.0, 0.0, 0.0]]) @ NADIR.T, atol=1e-6)
    summary = skip_summary(seq, 0, {0: len(pts)})  # what the BEV cache's meta.json and its log line say
    assert (summary['filtered_points'], summary['points_read']) == (3, 5)
    assert describe(seq.name, 2, summary).endswith("3 of 5 points dropped by the loader's filter")
    assert len(MarsSequence(tmp_path, SEQ, blind_m=0.0).points(0)) == 4  # the line filter alone
    with pytest.raises(DatasetError, match='blind_m=-1.0: expected a distance >= 0 m'):
        MarsSequence(tmp_path, SEQ, blind_m=-1.0)


@pytest.mark.parametrize('case, message', [
    ('no_bag', 'AMtown02.bag: bag not found'),
    ('no_gt_dir', r'rtk_position\]: topic not in bag \(topics: /livox/imu, /livox/lidar\) \(and no TUM ground '
                  r'truth .*ground_truth/gt/AMtown02\*.txt\)'),
    ('two_gt', r'several files \(AMtown02_old.txt, AMtown02gt.txt\)'),
    ('no_topic', r'\[/livox/lidar\]: topic not in bag \(topics: /livox/imu, /livox/points\)'),
    ('wrong_type', 'message type sensor_msgs/msg/PointCloud2, expected livox_ros_driver/msg/CustomMsg'),
    ('truncated', r'truncated message: 3 x 19-byte livox_ros_driver/msg/CustomPoint records do not fit'),
    ('unsorted_gt', 'AMtown02gt.txt: line 4: time'),
])
def test_bad_input_names_the_file(tmp_path, case, message):
    pytest.importorskip('rosbags')
    ts = noetic_typestore(livox=True)
    make_mars(tmp_path)
    bag, gt = tmp_path / f'{SEQ}.bag', tmp_path / 'ground_truth' / 'gt' / f'{SEQ}gt.txt'
    one = custom_msg(ts, T0_NS, frame_records(0))
    if case == 'no_bag':
        bag.unlink()
    elif case == 'no_gt_dir':
        for p in gt.parent.iterdir():
            p.unlink()
        gt.parent.rmdir()
    elif case == 'two_gt':
        (gt.parent / f'{SEQ}_old.txt').write_text(gt.read_text())
    elif case in ('no_topic', 'wrong_type', 'truncated'):
        bag.unlink()
        topic, msgtype, msg = {
            'no_topic': ('/livox/points', CUSTOM_MSG, one),
            'wrong_type': ('/livox/lidar', 'sensor_msgs/msg/PointCloud2',
                           pointcloud2(ts, T0_NS, np.zeros(2, dtype=[(n, 'f4') for n in 'xyz']),
                                       fields=(('x', 0, 7), ('y', 4, 7), ('z', 8, 7)), point_step=12)),
            'truncated': ('/livox/lidar', CUSTOM_MSG, bytes(ts.serialize_ros1(one, CUSTOM_MSG))[:-5]),
        }[case]
        write_bag(bag, topic, msgtype, [(T0_NS, msg)], livox=True, extra_topic='/livox/imu')
    elif case == 'unsorted_gt':
        lines = gt.read_text().splitlines()
        lines[2], lines[3] = lines[3], lines[2]
        gt.write_text('\n'.join(lines) + '\n')
    with pytest.raises(DatasetError, match=message) as err:
        MarsSequence(tmp_path, SEQ).points(0)
    assert '\n' not in str(err.value)


# ==== ground truth from the bag's RTK fixes and attitude (no TUM file) ====

RTK_OFFSET_S = 18.0  # RTK clock - LiDAR clock, s (e.g. a GPS-UTC leap-second offset)
LAT0, LON0, ALT0 = 22.5, 113.9, 100.0
WGS84_A, WGS84_E2 = 6378137.0, 6.69437999014e-3


def north_to_lat(north_m):
    """Latitude (deg) `north_m` metres north of LAT0 along the meridian (meridian radius of curvature; < 1 mm
    off over these few metres)."""
    s2 = np.sin(np.radians(LAT0)) ** 2
    meridian = WGS84_A * (1 - WGS84_E2) / (1 - WGS84_E2 * s2) ** 1.5
    return LAT0 + np.degrees(np.asarray(north_m) / meridian)


def make_rtk_bag(root: Path, rtk=True, attitude=True):
    """LiDAR frames k = 0..3 at T0 + 100 ms k (LiDAR clock); 5 Hz RTK fixes on a clock RTK_OFFSET_S ahead, flying
    north at 10 m/s from LAT0/LON0 (frame k is then k m north), with one NO_FIX fix at a wrong place; 50 Hz
    attitude with yaw +90 deg (body x = north)."""
    ts = noetic_typestore(livox=True)
    lidar = [(T0_NS + 100_000_000 * k + BAG_DELAY_NS, custom_msg(ts, T0_NS + 100_000_000 * k, frame_records(k)))
             for k in range(4)]
    topics = {'/livox/lidar': (CUSTOM_MSG, lidar)}
    start = T0_NS + int(RTK_OFFSET_S * 1e9)
    if rtk:
        fixes = []
        for j, dt in enumerate(np.arange(-0.2, 0.61, 0.2)):
            stamp = start + int(round(dt * 1e9))
            fix = navsatfix(ts, stamp, north_to_lat(10 * dt), LON0, ALT0) if j != 2 else \
                navsatfix(ts, stamp, LAT0 + 1.0, LON0, ALT0, status=-1)  # NO_FIX: must be dropped
            fixes.append((stamp, fix))
        topics['/dji_osdk_ros/rtk_position'] = ('sensor_msgs/msg/NavSatFix', fixes)
    if attitude:
        stamps = [start + int(round(dt * 1e9)) for dt in np.arange(-0.2, 0.61, 0.02)]
        topics['/dji_osdk_ros/attitude'] = ('geometry_msgs/msg/QuaternionStamped',
                                            [(t, quaternion_stamped(ts, t, YAW90)) for t in stamps])
    write_bag_topics(root / f'{SEQ}.bag', topics, livox=True)
    return root


def test_rtk_ground_truth_in_local_metres_with_time_offset_and_attitude(tmp_path):
    pytest.importorskip('rosbags')
    make_rtk_bag(tmp_path)
    tilt = np.eye(4)
    tilt[:3, :3] = [[0, 1, 0], [0, 0, 1], [1, 0, 0]]  # any rigid mount: LiDAR x along body z, y along x, z along y
    seq = MarsSequence(tmp_path, SEQ, time_offset_s=RTK_OFFSET_S, lidar_in_body=tilt)
    assert seq.ground_truth == 'rtk' and len(seq) == 4
    np.testing.assert_allclose(seq.times, T0_NS * 1e-9 + 0.1 * np.arange(4), atol=1e-6)  # the LiDAR clock
    # East-north-up metres from the first kept fix (2 m south of frame 0): frame k is k m north of frame 0.
    np.testing.assert_allclose(seq.poses[:, :3, 3] - seq.poses[0, :3, 3], [[0, k, 0] for k in range(4)], atol=2e-3)
    np.testing.assert_allclose(seq.poses[0, :3, 3], [0, 2, 0], atol=2e-3)
    yaw90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.testing.assert_allclose(seq.poses[:, :3, :3], np.tile(yaw90, (4, 1, 1)), atol=1e-9)  # world <- body
    assert seq.skipped['rtk_no_fix'] == 1 and seq.skipped['outside_gt'] == 0
    # Points come in the body frame: point 0, (3, 0.5, 1) m in the LiDAR frame, is (0.5, 1, 3) there.
    np.testing.assert_allclose(seq.points(2)[0, :3], [0.5, 1.0, 3.0], atol=1e-6)
    # 10-frame aggregation moves earlier frames into the latest with these poses: point 0 of frame 2
    # seen from frame 3, 1 m further north = 1 m along body x (yaw +90 deg).
    np.testing.assert_allclose(aggregate(seq, 3, 2)[0], [0.5 - 1.0, 1.0, 3.0], atol=3e-3)


def test_rtk_time_offset_is_explicit(tmp_path):
    pytest.importorskip('rosbags')
    make_rtk_bag(tmp_path)
    with pytest.raises(DatasetError, match=r'no frame lies within the RTK and attitude spans .*time_offset_s = 0.0'):
        MarsSequence(tmp_path, SEQ)  # the LiDAR stamps are 18 s before every fix


def test_rtk_needs_the_attitude_topic_and_tum_stays_accepted(tmp_path):
    pytest.importorskip('rosbags')
    make_rtk_bag(tmp_path, attitude=False)
    with pytest.raises(DatasetError, match=r'AMtown02.bag \[/dji_osdk_ros/attitude\]: topic not in bag'):
        MarsSequence(tmp_path, SEQ, time_offset_s=RTK_OFFSET_S)
    write_gt(tmp_path)  # a TUM file beside the bag: 'auto' takes it, 'rtk' still insists on the bag
    assert MarsSequence(tmp_path, SEQ).ground_truth == 'tum'
    with pytest.raises(DatasetError, match='attitude'):
        MarsSequence(tmp_path, SEQ, ground_truth='rtk', time_offset_s=RTK_OFFSET_S)


def test_geodetic_to_enu_is_metric():
    from datasets.poses import geodetic_to_enu
    enu = geodetic_to_enu(np.array([0.001, 0.0, 0.0]), np.array([0.0, 0.001, 0.0]), np.array([0.0, 0.0, 100.0]),
                          (0.0, 0.0, 0.0))
    # 1 mdeg at the equator: 110.574 m north (meridian arc), 111.319 m east (equator arc); straight up 100 m.
    np.testing.assert_allclose(enu, [[0, 110.574, 0], [111.319, 0, 0], [0, 0, 100]], atol=2e-3)


def test_protocol_passes_the_configured_time_offset_to_the_loader(tmp_path):
    # real.environments.mars.time_offset_s reaches MarsSequence, and the cache key names it.
    pytest.importorskip('rosbags')
    from datasets.protocol import open_sequences
    from utils.config import load_config
    make_rtk_bag(tmp_path / 'mars')
    cfg = load_config(None, ['protocol=real', f'real.data_root={tmp_path}', 'real.order=[mars]',
                             f'real.environments.mars.train={SEQ}', 'real.environments.mars.test=[]',
                             f'real.environments.mars.time_offset_s={RTK_OFFSET_S}'])
    train, tests, source = open_sequences(cfg, ['mars'])['mars']
    assert train.ground_truth == 'rtk' and len(train) == 4 and tests == []
    assert source['time_offset_s'] == RTK_OFFSET_S and source['ground_truth'] == 'auto' and source['mount'] == 'nadir'
    assert source['blind_m'] == 0.8 == train.blind_m
    assert source['loader_version'] == MarsSequence.version  # a loader fix (version bump) rebuilds its caches
