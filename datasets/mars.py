"""MARS-LVIG (DJI M300 UAV, Livox Avia) as a LidarSequence.

Step 6 of the OCLPlace protocol (paper §IV-A, Table I): train on AMtown02, test on AMtown01, each BEV built from
the latest 10 frames (paper §IV-A) with a height image. The aggregation itself is `datasets.base.aggregate(seq,
i, 10)`, which moves frames i-9..i into frame i with these poses. Format facts are from hku-mars/FAST-LIVO2
(config/MARS_LVIG.yaml, include/livox_ros_driver/CustomMsg.h). Needs `pip install rosbags`.

Layout, as distributed::

    <root>/<sequence>.bag                   ROS1 bag with /livox/lidar (livox_ros_driver/CustomMsg, 10 Hz),
                                            /dji_osdk_ros/rtk_position (sensor_msgs/NavSatFix, 5 Hz) and
                                            /dji_osdk_ros/attitude (geometry_msgs/QuaternionStamped, 100 Hz)
    <root>/ground_truth/gt/<sequence>*.txt  optional: a TUM trajectory `t x y z qx qy qz qw` made by hand,
                                            '#' comments allowed; the stem may carry a suffix (e.g. 'gt'),
                                            matched case-insensitively

Ground truth (`ground_truth=`): the dataset's maintainers give the RTK position topic as its ground truth,
translation only (hku-mars/FAST-LIVO2 issue #179), with a time offset to the LiDAR clock that users compensate
by hand. 'rtk' reads it natively: each fix (latitude, longitude, altitude; fixes with status NO_FIX or a
NaN dropped as ground-truth rows 'rtk_no_fix') becomes east-north-up metres in the tangent plane at the first
kept fix (`datasets.poses.geodetic_to_enu`, exact WGS-84), interpolated linearly at each LiDAR stamp +
`time_offset_s` (s, so that RTK clock = LiDAR header stamp + time_offset_s; 0 when the clocks agree). The
aggregation over 10 frames also needs orientation, which the RTK fix lacks; it comes from the flight
controller's attitude topic (body FLU -> ground ENU, the DJI Onboard SDK convention), Slerp-interpolated at the
same shifted stamps. The position is the RTK antenna's; its lever arm to the LiDAR (well under a metre) is
ignored, far below the 10 m revisit radius. 'tum' reads the TUM file above (its poses taken as the LiDAR's,
e.g. a LiDAR-inertial odometry's output; interpolated at the LiDAR stamp + `time_offset_s` too); 'auto'
(default) takes the TUM file when one exists, else RTK.

Mount (`lidar_in_body`): the Avia looks straight down, its boresight x towards the ground (the camera beside it
films nadir, and FAST-LIVO2's MARS_LVIG.yaml puts the camera's optical axis along LiDAR x), so in its own
frame the ground lies at x ~ +altitude, and a BEV of that frame's x-y plane would be a side view that the
40 m crop empties. The loader therefore gives points and poses in the UAV's body frame (x forward, y left,
z up, level in cruise), where the ground lies at z ~ -altitude as the height BEV and the synthetic world's
aerial sensor expect: points are `lidar_in_body` @ p and poses world <- body (RTK: the attitude itself; TUM:
the LiDAR's pose @ inv(lidar_in_body)), so every point's world position is unchanged. 'nadir' (default) is
boresight x -> body -z with the sensor's top (LiDAR z) towards the nose (body x), y -> y; 'nadir_z_aft',
'nadir_z_left' and 'nadir_z_right' turn the top aft, left or right; 'level' is the identity, for points
already in a level frame; a (4, 4) array sets any mount. The dataset publishes no LiDAR-to-body extrinsic
(FAST-LIVO2's camera extrinsic fixes the boresight, not which way the top faces). With TUM poses (the LiDAR's
own) the yaw of the mount only turns every BEV alike, which the rotation-invariant network does not see; with
RTK poses (the body's) a wrong yaw misaligns the 10 aggregated frames (one ground point seen while flying at
8 m/s smears over ~14 m with the top aft and 'nadir' assumed): check a few aggregated BEVs of AMtown02 for
doubled structure before trusting RTK-based images.

Points: CustomMsg points are 19-byte packed CustomPoint records (uint32 offset_time, float32 x y z, uint8
reflectivity, tag, line). Their layout, and the offset of the points array behind the variable-length header, are
taken from the bag's own embedded message definition and read as a zero-copy numpy view (rosbags' generic
deserialiser builds one Python object per point, ~40 ms per scan), then filtered as FAST-LIVO2 preprocesses
the Avia for MARS-LVIG (src/preprocess.cpp, avia_handler without features; config/MARS_LVIG.yaml: scan_line 6,
blind 0.8): points of a line >= AVIA_LINES, and points within `blind_m` of the sensor (the UAV's own frame and
landing gear, which would stand at the centre of every height BEV), are dropped; the tag bits are not read
(FAST-LIVO2 does not filter them either). Then they are moved into the body frame (Mount above).

Stamps: `times[i]` is header.stamp (the Livox driver sets it to `timebase`, the first point's time); the pose is
interpolated there (linear position, Slerp rotation). Bag receive time is not used.

Skip policy (counts in `.skipped`, written to the BEV cache's meta.json):
    'empty'              messages with no points;
    'duplicate_stamp'    messages repeating an earlier header stamp (the first is kept);
    'nonfinite_gt_rows'  ground-truth rows with a NaN/inf value (TUM);
    'rtk_no_fix'         RTK fixes with NO_FIX status or a NaN coordinate, attitude messages with a NaN or zero
                         quaternion (RTK);
    'outside_gt'         frames outside the ground-truth span (RTK: of both topics, after the time offset),
                         or inside a gap longer than max_gap_s;
    points with a NaN/inf coordinate are dropped when read (per scan in `.dropped_nonfinite`), and those of the
    filter above (per scan in `.dropped_filtered`).
The stationary start-hover frames (~75 s on AMtown01, ~50 s on AMtown02) are kept: dropping or subsampling them
by travelled distance is the stream's choice, not the loader's.
Errors (DatasetError naming the file): missing bag, no TUM file and no RTK topic, several GT candidates, a bag
without /livox/lidar (or the RTK / attitude topic) or with another message type, a points array longer than
the message, malformed GT lines.
"""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np

from scipy.spatial.transform import Rotation

from datasets.base import DatasetError
from datasets.poses import geodetic_to_enu, interpolate_poses, shift_origin
from datasets.rosbags_io import BagTopic, match_tum_ground_truth

log = logging.getLogger(__name__)



def _turned(yaw_deg: float) -> np.ndarray:
    """(4, 4) nadir mount turned about the body's vertical by yaw_deg: LiDAR x -> body -z (looking down), LiDAR
    z (the sensor's top) -> body x turned by yaw_deg (0: the nose, 90: left). Columns 0-2 are the body-frame
    directions of LiDAR x, y, z."""
    m = np.eye(4)
    m[:3, :3] = Rotation.from_euler('z', yaw_deg, degrees=True).as_matrix() @ [[0, 0, 1], [0, 1, 0], [-1, 0, 0]]
    return m


# LiDAR -> body FLU transforms (module docstring, Mount); real.environments.mars.mount names one
MOUNTS = {'nadir': _turned(0), 'nadir_z_aft': _turned(180), 'nadir_z_left': _turned(90),
          'nadir_z_right': _turned(-90), 'level': np.eye(4)}

CUSTOM_MSG = 'livox_ros_driver/msg/CustomMsg'
AVIA_LINES = 6  # the Avia's laser lines: CustomPoint.line is 0..5
NAV_SAT_FIX = 'sensor_msgs/msg/NavSatFix'
QUATERNION_STAMPED = 'geometry_msgs/msg/QuaternionStamped'
RTK_TOPIC = '/dji_osdk_ros/rtk_position'
ATTITUDE_TOPIC = '/dji_osdk_ros/attitude'


class MarsSequence:
    """One MARS-LVIG sequence: /livox/lidar frames with ground-truth poses interpolated at header stamps.

    root: dataset folder (layout in the module docstring); sequence: e.g. 'AMtown02'; topic: the Avia topic;
    ground_truth: 'auto', 'rtk' or 'tum' (module docstring); time_offset_s: ground-truth (RTK/attitude or TUM)
    clock minus LiDAR clock, s; lidar_in_body: a MOUNTS name or a (4, 4) LiDAR -> body FLU transform
    (module docstring, Mount); rtk_topic,
    attitude_topic: their topics; max_gap_s: largest ground-truth gap to interpolate across; origin_m: optional
    (3,) world origin in metres subtracted from every position; blind_m: points nearer the sensor are dropped
    (m; module docstring, Points).
    """

    version = 2  # bump when what the loader returns (points, poses, times, skips) changes: cache keys hold it
    # 2: the line and blind-range filter of FAST-LIVO2

    def __init__(self, root: str | Path, sequence: str, *, topic: str = '/livox/lidar', ground_truth: str = 'auto',
                 time_offset_s: float = 0.0, lidar_in_body: str | np.ndarray = 'nadir', rtk_topic: str = RTK_TOPIC,
                 attitude_topic: str = ATTITUDE_TOPIC, max_gap_s: float = 0.5, origin_m: np.ndarray | None = None,
                 blind_m: float = 0.8):
        if ground_truth not in ('auto', 'rtk', 'tum'):
            raise DatasetError(f"ground_truth={ground_truth!r}: expected 'auto', 'rtk' or 'tum'")
        if not blind_m >= 0.0:
            raise DatasetError(f'blind_m={blind_m!r}: expected a distance >= 0 m')
        root = Path(root)
        self.name = f"mars/{sequence}"
        self.blind_m = float(blind_m)
        self.dropped_nonfinite: dict[int, int] = {}  # scan index -> non-finite points dropped at last read
        self.dropped_filtered: dict[int, int] = {}  # scan index -> points of a bad line or within blind_m, same
        bag = root / f'{sequence}.bag'
        if not bag.is_file():
            raise DatasetError(f"{bag}: bag not found")
        gt_folder = root / 'ground_truth' / 'gt'
        if ground_truth == 'auto':
            ground_truth = 'tum' if _ground_truth_files(gt_folder, sequence) else 'rtk'
        gt_path = _ground_truth(gt_folder, sequence) if ground_truth == 'tum' else None
        self.ground_truth = ground_truth
        self.lidar_in_body = _mount(lidar_in_body)
        self._topic = BagTopic([bag], topic, CUSTOM_MSG, size_fields=('points',))
        self.skipped: Counter = Counter(self._topic.skipped)

        if gt_path is not None:
            self._messages, self.times, lidar_poses, skipped = match_tum_ground_truth(
                self._topic, gt_path, max_gap_s, origin_m, 'frame', time_offset_s)  # _messages: topic indices
            self.poses = lidar_poses @ np.linalg.inv(self.lidar_in_body)  # world <- body
        else:
            self._messages, self.times, self.poses, skipped = _match_rtk(
                self._topic, bag, rtk_topic, attitude_topic, time_offset_s, max_gap_s, origin_m,
                f"{gt_folder}/{sequence}*.txt")
        self.skipped.update(skipped)
        log.info("%s: %d frames, skipped %s", self.name, len(self), dict(self.skipped))

    def __len__(self) -> int:
        return len(self._messages)

    def points(self, i: int) -> np.ndarray:
        """(M, 4) float32 x, y, z (m, body frame: module docstring, Mount) and reflectivity (0-255) of frame i;
        non-finite points, points of a line >= AVIA_LINES and points within blind_m of the sensor dropped."""
        k = int(self._messages[i])
        raw = self._topic.raw(k)  # (re)opens the bag, so the layout below exists
        recs = self._topic.layout.sequence(raw, 'points')
        if not {'x', 'y', 'z', 'reflectivity', 'line'} <= set(recs.dtype.names):
            raise DatasetError(f"{self._topic.where}: CustomPoint lacks x/y/z/reflectivity/line "
                               f"(fields: {', '.join(recs.dtype.names)})")
        pts = np.column_stack([recs['x'], recs['y'], recs['z'], recs['reflectivity']]).astype(np.float32)
        finite = np.isfinite(pts).all(axis=1)
        self.dropped_nonfinite[i] = int((~finite).sum())
        # range in the sensor's own frame, before the mount; NaN ranges of non-finite points compare False
        with np.errstate(invalid='ignore'):
            kept = (recs['line'] < AVIA_LINES) & (np.einsum('ij,ij->i', pts[:, :3], pts[:, :3]) >= self.blind_m ** 2)
        self.dropped_filtered[i] = int(np.count_nonzero(finite & ~kept))
        pts = pts[finite & kept]
        rot, shift = self.lidar_in_body[:3, :3].astype(np.float32), self.lidar_in_body[:3, 3].astype(np.float32)
        pts[:, :3] = pts[:, :3] @ rot.T + shift
        return pts

    def close(self) -> None:
        """Close the bag file (points() reopens it)."""
        self._topic.close()


def _mount(lidar_in_body: str | np.ndarray) -> np.ndarray:
    """(4, 4) LiDAR -> body transform: a MOUNTS name or a given rigid transform."""
    expected = f"expected one of {', '.join(map(repr, MOUNTS))} or a (4, 4) array"
    if isinstance(lidar_in_body, str):
        if lidar_in_body not in MOUNTS:
            raise DatasetError(f"lidar_in_body={lidar_in_body!r}: {expected}")
        return MOUNTS[lidar_in_body].copy()
    try:
        m = np.asarray(lidar_in_body, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"lidar_in_body={lidar_in_body!r}: {expected}") from None
    rigid = m.shape == (4, 4) and np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-6) \
        and np.isclose(np.linalg.det(m[:3, :3]), 1.0) and np.allclose(m[3], [0, 0, 0, 1])
    if not rigid:
        raise DatasetError(f"lidar_in_body: not a (4, 4) rigid transform: {m.tolist()}")
    return m


def _ground_truth_files(folder: Path, sequence: str) -> list[Path]:
    """The .txt files in `folder` whose name starts with `sequence` (case-insensitive); [] without the folder."""
    return sorted(p for p in folder.glob('*.txt') if p.name.lower().startswith(sequence.lower()))


def _ground_truth(folder: Path, sequence: str) -> Path:
    """The one TUM file in `folder` whose name starts with `sequence` (case-insensitive) and ends in .txt."""
    if not folder.is_dir():
        raise DatasetError(f"{folder}: ground-truth folder not found")
    found = _ground_truth_files(folder, sequence)
    if len(found) != 1:
        what = 'no file' if not found else f"several files ({', '.join(p.name for p in found)})"
        raise DatasetError(f"{folder}: {what} matching {sequence}*.txt")
    return found[0]


def _read_topic(bag: Path, topic: str, msgtype: str, missing: str) -> tuple[np.ndarray, list]:
    """Header stamps (K,) int64 ns and decoded messages of a small topic; `missing` is added when it is absent."""
    try:
        reader = BagTopic([bag], topic, msgtype, size_fields=())
    except DatasetError as err:
        raise DatasetError(f"{err}{missing if 'topic not in bag' in str(err) else ''}") from None
    try:
        return reader.stamps_ns, [reader.deserialize(reader.raw(k)) for k in range(len(reader))]
    finally:
        reader.close()


def _match_rtk(lidar: BagTopic, bag: Path, rtk_topic: str, attitude_topic: str, time_offset_s: float,
               max_gap_s: float, origin_m, tum_pattern: str):
    """LiDAR header stamps matched to the bag's RTK fixes and attitude (module docstring), like
    match_tum_ground_truth: (kept message indices, times (N,) s on the LiDAR clock, world <- body poses
    (N, 4, 4), skips)."""
    hint = f" (and no TUM ground truth {tum_pattern})"
    rtk_ns, fixes = _read_topic(bag, rtk_topic, NAV_SAT_FIX, hint)
    geo = np.array([[f.latitude, f.longitude, f.altitude] for f in fixes], dtype=np.float64).reshape(-1, 3)
    fixed = np.array([f.status.status >= 0 for f in fixes], dtype=bool) & np.isfinite(geo).all(axis=1)
    att_ns, attitudes = _read_topic(bag, attitude_topic, QUATERNION_STAMPED, '')
    quat = np.array([[a.quaternion.x, a.quaternion.y, a.quaternion.z, a.quaternion.w] for a in attitudes],
                    dtype=np.float64).reshape(-1, 4)
    valid = np.isfinite(quat).all(axis=1) & (np.linalg.norm(quat, axis=1) > 1e-9)
    if fixed.sum() < 2 or valid.sum() < 2:
        topic = rtk_topic if fixed.sum() < 2 else attitude_topic
        raise DatasetError(f"{bag} [{topic}]: fewer than 2 usable messages (RTK fix / non-zero quaternion)")
    rtk_s, geo = rtk_ns[fixed] * 1e-9, geo[fixed]
    enu = geodetic_to_enu(geo[:, 0], geo[:, 1], geo[:, 2], tuple(geo[0]))  # metres from the first fix
    att_s, body = att_ns[valid] * 1e-9, Rotation.from_quat(quat[valid])
    stamps_s = lidar.stamps_ns * 1e-9
    query = stamps_s + time_offset_s  # on the RTK / attitude clock
    keep, position_poses = interpolate_poses(query, rtk_s, enu, Rotation.identity(len(rtk_s)), max_gap_s)
    keep_att, attitude_poses = interpolate_poses(query, att_s, np.zeros((len(att_s), 3)), body, max_gap_s)
    both = keep & keep_att
    if not both.any():
        raise DatasetError(f"{lidar.where}: no frame lies within the RTK and attitude spans of {bag} "
                           f"(time_offset_s = {time_offset_s} s: RTK clock - LiDAR clock)")
    poses = attitude_poses[both[keep_att]]  # world ENU <- body
    poses[:, :3, 3] = position_poses[both[keep], :3, 3]
    skipped = {'rtk_no_fix': int((~fixed).sum() + (~valid).sum()), 'outside_gt': int((~both).sum())}
    return np.flatnonzero(both), stamps_s[both], shift_origin(poses, origin_m), skipped
