"""LiDAR odometry for the loop detector when the caller gives no poses: KISS-ICP (PyPI `kiss-icp`, an optional
extra: `pip install kiss-icp`) run on the raw scans, no ground truth.

Scans are taken as they come (no deskewing: a scan's per-point times are not part of the detector's input).
`state_dict` holds everything KISS-ICP carries from scan to scan, so `LoopDetector.load` continues the same
trajectory: the last pose and motion, the local map's points and the adaptive threshold's history. The
threshold's running sums live in C++ with no getter, so the model deviations that fed them are kept (one 4x4
per scan) and replayed into a fresh estimator.
"""
from __future__ import annotations

import numpy as np


def kiss_icp_available() -> bool:
    try:
        import kiss_icp  # noqa: F401
    except ImportError:
        return False
    return True


class _RecordedThreshold:
    """KISS-ICP's threshold estimator, also keeping every model deviation it was given (for state_dict)."""

    def __init__(self, inner):
        self.inner = inner
        self.deviations: list[np.ndarray] = []

    def get_threshold(self) -> float:
        return self.inner.get_threshold()

    def update_model_deviation(self, model_deviation: np.ndarray) -> None:
        self.deviations.append(np.array(model_deviation, dtype=np.float64))
        self.inner.update_model_deviation(model_deviation)


class KissOdometry:
    """update(points (M, >=3), stamp s) -> (4, 4) world <- sensor pose; the first scan is the world origin
    (or `origin`)."""

    def __init__(self, max_range_m: float, voxel_m: float, max_points_per_voxel: int,
                 origin: np.ndarray | None = None):
        try:
            from kiss_icp.config import KISSConfig
            from kiss_icp.kiss_icp import KissICP
        except ImportError:
            raise ImportError('loop_closure.odometry=kiss_icp needs the optional package kiss-icp '
                              '(pip install kiss-icp)') from None
        cfg = KISSConfig()
        cfg.data.max_range, cfg.data.deskew, cfg.mapping.voxel_size = max_range_m, False, voxel_m
        cfg.mapping.max_points_per_voxel = max_points_per_voxel
        self._kiss = KissICP(cfg)
        self._threshold = self._kiss.adaptive_threshold = _RecordedThreshold(self._kiss.adaptive_threshold)
        self.origin = np.eye(4) if origin is None else np.asarray(origin, dtype=np.float64)

    def update(self, points: np.ndarray, stamp: float) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64)[:, :3]
        self._kiss.register_frame(pts, np.zeros(len(pts)))
        return self.origin @ self._kiss.last_pose

    def state_dict(self) -> dict:
        """origin, last pose and motion (4, 4), local map (P, 3) in KISS-ICP's frame, deviations (S, 4, 4)."""
        k = self._kiss
        deviations = np.stack(self._threshold.deviations) if self._threshold.deviations else np.zeros((0, 4, 4))
        return {'origin': self.origin.copy(), 'last_pose': np.array(k.last_pose), 'last_delta': np.array(k.last_delta),
                'map': np.asarray(k.local_map.point_cloud(), dtype=np.float64).reshape(-1, 3),
                'deviations': deviations}

    def load_state_dict(self, sd: dict) -> None:
        """Continue from `state_dict` (on an odometry built with the same range, voxel size and points per voxel)."""
        k = self._kiss
        self.origin = np.asarray(sd['origin'], dtype=np.float64)
        k.last_pose, k.last_delta = (np.asarray(sd[key], dtype=np.float64) for key in ('last_pose', 'last_delta'))
        k.local_map.clear()
        if len(sd['map']):
            k.local_map.add_points(np.asarray(sd['map'], dtype=np.float64))
        for deviation in np.asarray(sd['deviations'], dtype=np.float64):
            self._threshold.update_model_deviation(deviation)
