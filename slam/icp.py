"""Geometric verification of a loop candidate: point-to-point ICP of two voxel-downsampled scans.

Dependency-free (scipy's cKDTree): the query scan is aligned to the match scan from an initial yaw (the BEV
estimate, slam/yaw.py) and zero translation, with a correspondence distance that shrinks over the iterations
(coarse to fine, so a few metres of lateral offset between two visits still converge). The result's
`fitness` is the share of query points with a match point within `inlier_m` after alignment and `rmse` the
RMS distance of those inliers; a candidate is verified when both pass the thresholds of loop_closure.verify
(same place: much of one scan lies on the other, tightly) and the translation is that of a revisit.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from models.bev import voxel_centroids


@dataclass
class Registration:
    pose: np.ndarray   # (4, 4) match <- query: p_match = R p_query + t
    fitness: float     # share of query points with a match point within inlier_m, [0, 1]
    rmse_m: float      # RMS distance of those inliers, m (inf without inliers)

    @property
    def translation_m(self) -> float:
        return float(np.linalg.norm(self.pose[:3, 3]))


def downsample(points: np.ndarray, voxel_m: float, max_range_m: float, max_points: int,
               ground_m: float) -> np.ndarray:
    """(M, >=3) sensor-frame points -> (n <= max_points, 3) float32 voxel centroids within max_range_m
    (horizontal) and more than ground_m above the scan's ground (its 10th height percentile: the ground plane
    aligns in any two scans and would make every candidate fit); a fixed stride thins them to max_points."""
    pts = np.asarray(points)[:, :3]
    pts = pts[np.all(np.isfinite(pts), axis=1) & (np.hypot(pts[:, 0], pts[:, 1]) < max_range_m)]
    if len(pts):
        pts = pts[pts[:, 2] > np.percentile(pts[:, 2], 10) + ground_m]
    if len(pts) == 0:
        return np.zeros((0, 3), np.float32)
    cents = voxel_centroids(pts, voxel_m)
    stride = -(-len(cents) // max_points)  # ceil
    return cents[::stride].astype(np.float32)


def yaw_pose(yaw_deg: float) -> np.ndarray:
    """(4, 4) rotation about z by yaw_deg, no translation."""
    a = np.deg2rad(yaw_deg)
    pose = np.eye(4)
    pose[:2, :2] = [[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]]
    return pose


def _kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform minimising sum |R src + t - dst|^2 over paired (k, 3) points."""
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    u, _, vt = np.linalg.svd((src - mu_s).T @ (dst - mu_d))
    d = np.sign(np.linalg.det(vt.T @ u.T))  # no reflection
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rot, mu_d - rot @ mu_s
    return pose


def icp(query: np.ndarray, match: np.ndarray, init: np.ndarray, iterations: int, max_corr_m: float,
        inlier_m: float, tree: cKDTree | None = None) -> Registration:
    """Align (n, 3) query points to (m, 3) match points from `init` (4, 4): `iterations` point-to-point steps,
    the correspondence distance going linearly from max_corr_m down to inlier_m. `tree` may be a cKDTree of
    `match` built once."""
    if len(query) < 3 or len(match) < 3:
        return Registration(init.copy(), 0.0, float('inf'))
    tree = cKDTree(match) if tree is None else tree
    src = np.asarray(query, dtype=np.float64)
    pose = init.copy()
    for radius in np.linspace(max_corr_m, inlier_m, iterations):
        moved = src @ pose[:3, :3].T + pose[:3, 3]
        dist, idx = tree.query(moved, distance_upper_bound=radius)
        ok = np.isfinite(dist)
        if np.count_nonzero(ok) < 3:
            break
        pose = _kabsch(moved[ok], match[idx[ok]]) @ pose
    dist, _ = tree.query(src @ pose[:3, :3].T + pose[:3, 3], distance_upper_bound=inlier_m)
    ok = np.isfinite(dist)
    rmse = float(np.sqrt(np.mean(dist[ok] ** 2))) if ok.any() else float('inf')
    return Registration(pose, float(np.count_nonzero(ok)) / len(src), rmse)
