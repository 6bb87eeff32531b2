"""MARS-LVIG (DJI M300 UAV, Livox Avia) as a LidarSequence.

Step 6 of the OCLPlace protocol (paper §IV-A, Table I): train on AMtown02, test on AMtown01, each BEV built from
the latest 10 frames (paper §IV-A) with a height image. The aggregation itself is `datasets.base.aggregate(seq,
i, 10)`, which moves frames i-9..i into frame i with these poses. Format facts are from hku-mars/FAST-LIVO2
(config/MARS_LVIG.yaml, include/livox_ros_driver/CustomMsg.h). Needs `pip install rosbags`.

Layout, as distributed::

    <root>/<sequence>.bag                   ROS1 bag with /livox/lidar (livox_ros_driver/CustomMsg, 10 Hz)
    <root>/ground_truth/gt/<sequence>*.txt  TUM ground truth `t x y z qx qy qz qw`, '#' comments allowed;
                                            the stem may carry a suffix (e.g. 'gt'), matched case-insensitively

Points: CustomMsg points are 19-byte packed CustomPoint records (uint32 offset_time, float32 x y z, uint8
reflectivity, tag, line). Their layout, and the offset of the points array behind the variable-length header, are
taken from the bag's own embedded message definition and read as a zero-copy numpy view (rosbags' generic
deserialiser builds one Python object per point, ~40 ms per scan). Points are in the Avia frame (x forward along
the boresight, y left, z up); no tag/line filtering is applied.

Stamps: `times[i]` is header.stamp (the Livox driver sets it to `timebase`, the first point's time); the pose is
interpolated there (linear position, Slerp rotation). Bag receive time is not used.

Skip policy (counts in `.skipped`, written to the BEV cache's meta.json):
    'empty'              messages with no points;
    'duplicate_stamp'    messages repeating an earlier header stamp (the first is kept);
    'nonfinite_gt_rows'  ground-truth rows with a NaN/inf value;
    'outside_gt'         frames outside the ground-truth span, or inside a gap longer than max_gap_s;
    points with a NaN/inf coordinate are dropped when read (per scan in `.dropped_nonfinite`).
The stationary start-hover frames (~75 s on AMtown01, ~50 s on AMtown02) are kept: dropping or subsampling them
by travelled distance is the stream's choice, not the loader's.
Errors (DatasetError naming the file): missing bag or GT file, several GT candidates, a bag without /livox/lidar
or with another message type, a points array longer than the message, malformed GT lines.
"""
from __future__ import annotations

import logging
from collections import Counter
from pathlib import Path

import numpy as np

from datasets.base import DatasetError
from datasets.rosbags_io import BagTopic, match_tum_ground_truth

log = logging.getLogger(__name__)

CUSTOM_MSG = 'livox_ros_driver/msg/CustomMsg'


class MarsSequence:
    """One MARS-LVIG sequence: /livox/lidar frames with ground-truth poses interpolated at header stamps.

    root: dataset folder (layout in the module docstring); sequence: e.g. 'AMtown02'; topic: the Avia topic;
    max_gap_s: largest ground-truth gap to interpolate across; origin_m: optional (3,) world origin in metres
    subtracted from every position.
    """

    def __init__(self, root: str | Path, sequence: str, *, topic: str = '/livox/lidar', max_gap_s: float = 0.5,
                 origin_m: np.ndarray | None = None):
        root = Path(root)
        self.name = f"mars/{sequence}"
        self.dropped_nonfinite: dict[int, int] = {}  # scan index -> non-finite points dropped at last read
        bag = root / f'{sequence}.bag'
        if not bag.is_file():
            raise DatasetError(f"{bag}: bag not found")
        gt_path = _ground_truth(root / 'ground_truth' / 'gt', sequence)
        self._topic = BagTopic([bag], topic, CUSTOM_MSG, size_fields=('points',))
        self.skipped: Counter = Counter(self._topic.skipped)

        self._messages, self.times, self.poses, skipped = match_tum_ground_truth(
            self._topic, gt_path, max_gap_s, origin_m, 'frame')  # _messages: index into the topic's messages
        self.skipped.update(skipped)
        log.info("%s: %d frames, skipped %s", self.name, len(self), dict(self.skipped))

    def __len__(self) -> int:
        return len(self._messages)

    @property
    def nonfinite_points(self) -> int:
        """Non-finite points dropped from the scans read so far (each scan once)."""
        return sum(self.dropped_nonfinite.values())

    def points(self, i: int) -> np.ndarray:
        """(M, 4) float32 x, y, z (m, Avia frame) and reflectivity (0-255) of frame i; non-finite points dropped."""
        k = int(self._messages[i])
        raw = self._topic.raw(k)  # (re)opens the bag, so the layout below exists
        recs = self._topic.layout.sequence(raw, 'points')
        if not {'x', 'y', 'z', 'reflectivity'} <= set(recs.dtype.names):
            raise DatasetError(f"{self._topic.where}: CustomPoint lacks x/y/z/reflectivity "
                               f"(fields: {', '.join(recs.dtype.names)})")
        pts = np.column_stack([recs['x'], recs['y'], recs['z'], recs['reflectivity']]).astype(np.float32)
        finite = np.isfinite(pts).all(axis=1)
        self.dropped_nonfinite[i] = int((~finite).sum())
        return pts[finite]

    def close(self) -> None:
        """Close the bag file (points() reopens it)."""
        self._topic.close()


def _ground_truth(folder: Path, sequence: str) -> Path:
    """The one TUM file in `folder` whose name starts with `sequence` (case-insensitive) and ends in .txt."""
    if not folder.is_dir():
        raise DatasetError(f"{folder}: ground-truth folder not found")
    found = sorted(p for p in folder.glob('*.txt') if p.name.lower().startswith(sequence.lower()))
    if len(found) != 1:
        what = 'no file' if not found else f"several files ({', '.join(p.name for p in found)})"
        raise DatasetError(f"{folder}: {what} matching {sequence}*.txt")
    return found[0]
