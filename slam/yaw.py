"""Relative yaw of two BEV images (models/bev.py layout: x forward is up, y left is left, sensor at the centre).

Both images are resampled on a polar grid around the sensor (rings of one pixel, `sectors` angular bins); a
rotation of the sensor about z is then a circular shift along the sector axis, found as the peak of the
circular cross-correlation of the ring-centred polar images (one FFT per image). A translation between the
two scans bends the polar image, so this is an initial guess for ICP (slam/icp.py), not a measurement.
"""
from __future__ import annotations

import numpy as np

SECTORS = 120  # 3 degree bins


def polar(image: np.ndarray, sectors: int = SECTORS) -> np.ndarray:
    """(S, S) BEV image -> (S // 2, sectors) float32: ring r (pixels from the centre, 1..S//2) at angle
    2*pi*k/sectors counter-clockwise from x (forward), nearest-pixel sampling, each ring minus its mean."""
    size = image.shape[0]
    c = size // 2
    r = np.arange(1, c + 1, dtype=np.float64)[:, None]
    theta = 2 * np.pi * np.arange(sectors) / sectors
    rows = np.clip(np.rint(c - r * np.cos(theta)), 0, size - 1).astype(np.intp)  # row = c - x
    cols = np.clip(np.rint(c - r * np.sin(theta)), 0, size - 1).astype(np.intp)  # col = c - y
    p = np.asarray(image, dtype=np.float32)[rows, cols]
    return p - p.mean(axis=1, keepdims=True)


def relative_yaw(query: np.ndarray, match: np.ndarray, sectors: int = SECTORS) -> float:
    """Yaw in degrees, in (-180, 180], of the rotation Rz(yaw) that turns directions of the query's sensor frame
    into the match's: a landmark at angle a in the query image appears at a + yaw in the match image."""
    fq = np.fft.rfft(polar(query, sectors), axis=1)
    fm = np.fft.rfft(polar(match, sectors), axis=1)
    corr = np.fft.irfft((np.conj(fq) * fm).sum(axis=0), n=sectors)  # corr[s] = sum_a P_q(a) P_m(a + s)
    yaw = 360.0 * int(np.argmax(corr)) / sectors
    return yaw - 360.0 if yaw > 180.0 else yaw
