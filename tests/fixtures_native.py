"""Writers of tiny LiDAR datasets in each dataset's exact native on-disk format.

No wheel ships real scans, so the loader tests write tens of points per scan at test time. Record layouts are
written out here from each dataset's format description (its sources are named in the loader's docstring),
independently of the loaders' own dtypes, so a wrong loader dtype fails the tests instead of agreeing with itself.
ROS1 bags are real bags written with rosbags.rosbag1.Writer and the Noetic typestore; the bag writers import
rosbags lazily (callers skip without it).
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

NCLT_RECORD = np.dtype([('x', '<u2'), ('y', '<u2'), ('z', '<u2'), ('intensity', 'u1'), ('laser_id', 'u1')])
HELIPR_VELODYNE_RECORD = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4'),
                                   ('ring', '<u2'), ('time', '<f4')])
WILDPLACES_RECORD = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('intensity', '<f4')])
# velodyne_pointcloud XYZIRT as BotanicGarden publishes it: packed, 22-byte stride.
XYZIRT_FIELDS = (('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('intensity', 12, 7), ('ring', 16, 4), ('time', 18, 7))
XYZIRT_STEP = 22
LIVOX_POINT = np.dtype([('offset_time', '<u4'), ('x', '<f4'), ('y', '<f4'), ('z', '<f4'),
                        ('reflectivity', 'u1'), ('tag', 'u1'), ('line', 'u1')])


def records(dtype: np.dtype, **columns: Any) -> np.ndarray:
    """A structured array of `dtype` filled column by column (missing columns are zero)."""
    n = len(next(iter(columns.values())))
    out = np.zeros(n, dtype=dtype)
    for name, values in columns.items():
        out[name] = values
    return out


def write_binary(path: Path, recs: np.ndarray) -> Path:
    """Raw little-endian records, no header (NCLT, HeLiPR, Wild-Places v3, KITTI-style .bin)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    recs.tofile(path)
    return path


def write_nclt_groundtruth(path: Path, rows: np.ndarray) -> Path:
    """groundtruth_<date>.csv: header-less `utime,x,y,z,roll,pitch,yaw`; utime printed as an integer."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join([str(int(r[0]))] + [repr(float(v)) for v in r[1:]]) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_helipr_gt(path: Path, t_ns: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray) -> Path:
    """LiDAR_GT/[global_]Velodyne_gt.txt: space-separated `t_ns x y z qx qy qz qw`, no header."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [" ".join([str(int(t))] + [repr(float(v)) for v in (*p, *q)]) for t, p, q in zip(t_ns, xyz, quat_xyzw)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_tum(path: Path, t_s: np.ndarray, xyz: np.ndarray, quat_xyzw: np.ndarray) -> Path:
    """TUM trajectory `t x y z qx qy qz qw` (s, m, scalar-last) with a '#' comment line, as MARS-LVIG ships it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(repr(float(v)) for v in (t, *p, *q)) for t, p, q in zip(t_s, xyz, quat_xyzw)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_wildplaces_csv(path: Path, time_column: str, times: list[str], xyz: np.ndarray,
                         quat_xyzw: np.ndarray) -> Path:
    """submap_poses.csv / poses_aligned.csv: header `<time_column>,x,y,z,qx,qy,qz,qw`, time kept as a string."""
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [f"{time_column},x,y,z,qx,qy,qz,qw"]
    lines += [",".join([t] + [repr(float(v)) for v in (*p, *q)]) for t, p, q in zip(times, xyz, quat_xyzw)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_pcd(path: Path, xyzi: np.ndarray) -> Path:
    """A Wild-Places v1/v2 style binary .pcd with fields x y z intensity (pypcd4)."""
    from pypcd4 import PointCloud

    path.parent.mkdir(parents=True, exist_ok=True)
    PointCloud.from_xyzi_points(xyzi.astype(np.float32)).save(path)
    return path


def noetic_typestore(livox: bool = False) -> Any:
    """The ROS1 Noetic typestore the bag writers use, with the Livox types registered when asked."""
    from rosbags.typesys import Stores, get_typestore

    from datasets.rosbags_io import register_livox_types

    typestore = get_typestore(Stores.ROS1_NOETIC)
    if livox:
        register_livox_types(typestore)
    return typestore


def _header(typestore: Any, stamp_ns: int, frame_id: str) -> Any:
    types = typestore.types
    stamp = types['builtin_interfaces/msg/Time'](sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
    return types['std_msgs/msg/Header'](seq=0, stamp=stamp, frame_id=frame_id)


def pointcloud2(typestore: Any, stamp_ns: int, recs: np.ndarray, fields: tuple = XYZIRT_FIELDS,
                point_step: int = XYZIRT_STEP, height: int = 1, row_pad: int = 0, big_endian: bool = False) -> Any:
    """A sensor_msgs/PointCloud2 holding `recs` (any structured array whose fields match `fields`).

    fields: (name, offset, PointField datatype) triples; the points are serialised at those offsets with
    `point_step` stride in the requested byte order, as `height` rows of `row_pad` extra bytes each.
    """
    types = typestore.types
    order = '>' if big_endian else '<'
    codes = {2: 'u1', 4: 'u2', 7: 'f4', 8: 'f8'}
    dtype = np.dtype({'names': [f[0] for f in fields], 'formats': [order + codes[f[2]] for f in fields],
                      'offsets': [f[1] for f in fields], 'itemsize': point_step})
    packed = np.zeros(len(recs), dtype=dtype)
    for name, _, _ in fields:
        packed[name] = recs[name]
    width = len(recs) // height
    row_step = width * point_step + row_pad
    rows = np.zeros((height, row_step), dtype=np.uint8)
    rows[:, :width * point_step] = packed.view(np.uint8).reshape(height, width * point_step)
    point_fields = [types['sensor_msgs/msg/PointField'](name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    return types['sensor_msgs/msg/PointCloud2'](
        header=_header(typestore, stamp_ns, 'velodyne'), height=height, width=width, fields=point_fields,
        is_bigendian=big_endian, point_step=point_step, row_step=row_step, data=rows.reshape(-1), is_dense=True)


def custom_msg(typestore: Any, stamp_ns: int, recs: np.ndarray) -> Any:
    """A livox_ros_driver/msg/CustomMsg with header.stamp = timebase = stamp_ns and points from LIVOX_POINT recs."""
    types = typestore.types
    point = types['livox_ros_driver/msg/CustomPoint']
    points = [point(offset_time=int(r['offset_time']), x=float(r['x']), y=float(r['y']), z=float(r['z']),
                    reflectivity=int(r['reflectivity']), tag=int(r['tag']), line=int(r['line'])) for r in recs]
    return types['livox_ros_driver/msg/CustomMsg'](
        header=_header(typestore, stamp_ns, 'livox_frame'), timebase=stamp_ns, point_num=len(points), lidar_id=0,
        rsvd=np.zeros(3, dtype=np.uint8), points=points)


def write_bag(path: Path, topic: str, msgtype: str, messages: list[tuple[int, Any]], livox: bool = False,
              extra_topic: str | None = None) -> Path:
    """A ROS1 bag with `messages` = [(bag time ns, message object or raw ROS1 bytes)] on `topic` (rosbags
    Writer, Noetic types; raw bytes are written as they are, e.g. a deliberately truncated message).

    extra_topic adds one std_msgs/String message there, so tests see a bag with more than one topic.
    """
    from rosbags.rosbag1 import Writer

    typestore = noetic_typestore(livox)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as writer:
        conn = writer.add_connection(topic, msgtype, typestore=typestore)
        if extra_topic is not None:
            other = writer.add_connection(extra_topic, 'std_msgs/msg/String', typestore=typestore)
            text = typestore.types['std_msgs/msg/String'](data='hello')
            writer.write(other, messages[0][0], typestore.serialize_ros1(text, 'std_msgs/msg/String'))
        for bag_ns, msg in messages:
            raw = msg if isinstance(msg, bytes) else typestore.serialize_ros1(msg, msgtype)
            writer.write(conn, bag_ns, raw)
    return path


def navsatfix(typestore: Any, stamp_ns: int, lat_deg: float, lon_deg: float, alt_m: float, status: int = 0) -> Any:
    """A sensor_msgs/NavSatFix as DJI's /dji_osdk_ros/rtk_position publishes it (status -1 = NO_FIX)."""
    types = typestore.types
    return types['sensor_msgs/msg/NavSatFix'](
        header=_header(typestore, stamp_ns, 'gps'),
        status=types['sensor_msgs/msg/NavSatStatus'](status=status, service=1),
        latitude=lat_deg, longitude=lon_deg, altitude=alt_m, position_covariance=np.zeros(9),
        position_covariance_type=0)


def quaternion_stamped(typestore: Any, stamp_ns: int, quat_xyzw) -> Any:
    """A geometry_msgs/QuaternionStamped as DJI's /dji_osdk_ros/attitude publishes it (body FLU -> ENU)."""
    types = typestore.types
    x, y, z, w = (float(v) for v in quat_xyzw)
    return types['geometry_msgs/msg/QuaternionStamped'](
        header=_header(typestore, stamp_ns, 'body_FLU'),
        quaternion=types['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w))


def write_bag_topics(path: Path, topics: dict[str, tuple[str, list[tuple[int, Any]]]], livox: bool = False) -> Path:
    """A ROS1 bag with several topics: {topic: (msgtype, [(bag time ns, message object)])}, written in time order."""
    from rosbags.rosbag1 import Writer

    typestore = noetic_typestore(livox)
    path.parent.mkdir(parents=True, exist_ok=True)
    with Writer(path) as writer:
        conns = {topic: writer.add_connection(topic, msgtype, typestore=typestore)
                 for topic, (msgtype, _) in topics.items()}
        rows = sorted(((ns, topic, k) for topic, (_, msgs) in topics.items() for k, (ns, _) in enumerate(msgs)))
        for ns, topic, k in rows:
            msgtype, msgs = topics[topic]
            writer.write(conns[topic], ns, typestore.serialize_ros1(msgs[k][1], msgtype))
    return path
