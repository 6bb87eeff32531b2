"""LiDAR odometry for the loop detector when the caller gives no poses: KISS-ICP (PyPI `kiss-icp`, an optional
extra: `pip install kiss-icp`) run on the raw scans, no ground truth.

Scans are taken as they come (no deskewing: a scan's per-point times are not part of the detector's input).
After `LoopDetector.load` the odometry starts again from the saved last pose: KISS-ICP's local map is not
saved, so the first scans after a reload register against a fresh map.
"""
from __future__ import annotations

import numpy as np


def kiss_icp_available() -> bool:
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        return False
    return True


class KissOdometry:
    """update(points (M, >=3), stamp s) -> (4, 4) world <- sensor pose; the first scan is the world origin
    (or `origin`)."""

    def __init__(self, max_range_m: float, voxel_m: float, origin: np.ndarray | None = None):
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError:
            raise ImportError('loop_closure.odometry=kiss_icp needs the optional package kiss-icp '
                              '(pip install kiss-icp)') from None
        cfg = KISSConfig()
        cfg.data.max_range, cfg.data.deskew, cfg.mapping.voxel_size = max_range_m, False, voxel_m
        self._kiss = KissICP(cfg)
        self.origin = np.eye(4) if origin is None else np.asarray(origin, dtype=np.float64)

    def update(self, points: np.ndarray, stamp: float) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        self._kiss.register_frame(pts, np.zeros(len(pts)))
        return self.origin @ self._kiss.last_pose
