"""LiDAR sensor models of the synthetic world: the beam layouts of the paper's sensors (Table I).

Spinning Velodynes (HDL-64E, HDL-32E, VLP-16) fire a fixed fan of beams at evenly spaced azimuths; the
Livox Avia of MARS-LVIG draws a non-repetitive rosette (two counter-rotating Risley prisms, six lasers), so
the pattern of each 0.1 s frame differs from the last. Directions are unit vectors in the sensor frame
(x forward, y left, z up); the Avia is mounted looking straight down (boresight -z), so its points stay in a
level body frame and the ground lies at z ~ -altitude, as the height BEV expects.

Measurement model (applied to ray-cast ranges): Gaussian range noise, random dropout that grows with range
(weak far returns), dropout bands in azimuth, a minimum and maximum range, reflectance quantised to 0.01 as
in KITTI files, with weak returns reading zero intensity.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SpinningLidar:
    name: str
    elevations_deg: tuple[float, ...]  # beam elevations, degrees (positive up)
    columns: int                       # native firings per revolution (horizontal resolution 360/columns deg)
    rate_hz: float                     # revolutions per second
    max_range_m: float
    min_range_m: float
    range_noise_m: float               # 1-sigma range noise, m
    # Rays blocked by the carrying vehicle, as a sensor-frame box (xmin, xmax, ymin, ymax, zmin, zmax), m.
    ego_box: tuple[float, float, float, float, float, float] | None = None


@dataclass(frozen=True)
class RosetteLidar:
    name: str
    fov_deg: tuple[float, float]       # full field of view along sensor x and y, degrees
    points_per_frame: int              # native returns per frame (240 k points/s at 10 Hz)
    rate_hz: float
    prism_hz: tuple[float, float]      # rotation rates of the two prisms (opposite signs: a rosette)
    lasers: int                        # parallel lasers, offset along x
    laser_spacing_deg: float
    max_range_m: float
    min_range_m: float
    range_noise_m: float


Sensor = SpinningLidar | RosetteLidar

# KITTI's HDL-64E: upper block +2 to -8.33 deg (1/3 deg steps), lower block -8.83 to -24.8 deg (~1/2 deg),
# ~2170 firings per turn at 10 Hz (the real scans hold up to ~2160 points per ring). The car roof and bonnet
# hide part of the lowest rings (the real scans lose up to ~45 % of the bottom ring).
HDL64E = SpinningLidar(
    name='HDL-64E', elevations_deg=tuple(np.r_[np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)]),
    columns=2170, rate_hz=10.0, max_range_m=80.0, min_range_m=2.5, range_noise_m=0.02,
    ego_box=(-1.5, 1.3, -0.65, 0.65, -3.0, -0.45))
HDL32E = SpinningLidar(
    name='HDL-32E', elevations_deg=tuple(np.linspace(10.67, -30.67, 32)), columns=2170, rate_hz=10.0,
    max_range_m=80.0, min_range_m=1.0, range_noise_m=0.02, ego_box=(-0.5, 0.5, -0.4, 0.4, -3.0, -0.35))
VLP16 = SpinningLidar(
    name='VLP-16', elevations_deg=tuple(np.linspace(-15.0, 15.0, 16)), columns=1800, rate_hz=10.0,
    max_range_m=100.0, min_range_m=0.5, range_noise_m=0.03)
LIVOX_AVIA = RosetteLidar(
    name='Livox Avia', fov_deg=(70.4, 77.2), points_per_frame=24000, rate_hz=10.0, prism_hz=(59.3, -41.7),
    lasers=6, laser_spacing_deg=0.8, max_range_m=190.0, min_range_m=1.0, range_noise_m=0.02)


def _slab_blocked(dirs: np.ndarray, box: tuple[float, ...]) -> np.ndarray:
    """(R,) bool: rays from the origin along (R, 3) dirs that enter the box (the origin may lie inside)."""
    lo = np.array(box[0::2])
    hi = np.array(box[1::2])
    with np.errstate(divide='ignore', invalid='ignore'):
        t1 = lo / dirs
        t2 = hi / dirs
    t_near = np.nanmax(np.minimum(t1, t2), axis=1)
    t_far = np.nanmin(np.maximum(t1, t2), axis=1)
    return (t_near <= t_far) & (t_far > 0)


def spinning_directions(sensor: SpinningLidar, azimuth_scale: float, rng: np.random.Generator) -> np.ndarray:
    """(R, 3) unit sensor-frame directions of one revolution, ego-blocked rays removed.

    The revolution starts at a random azimuth (a real scan is not phase-locked to the pose), and
    azimuth_scale keeps that fraction of the native firings per beam.
    """
    cols = max(1, int(round(sensor.columns * azimuth_scale)))
    az = rng.uniform(0, 2 * np.pi) + np.arange(cols) * (2 * np.pi / cols)
    el = np.radians(np.asarray(sensor.elevations_deg))
    cos_el = np.cos(el)[:, None]
    dirs = np.stack(np.broadcast_arrays(cos_el * np.cos(az), cos_el * np.sin(az), np.sin(el)[:, None]), -1)
    dirs = dirs.reshape(-1, 3)
    if sensor.ego_box is not None:
        dirs = dirs[~_slab_blocked(dirs, sensor.ego_box)]
    return dirs


def rosette_directions(sensor: RosetteLidar, azimuth_scale: float, t0_s: float) -> np.ndarray:
    """(R, 3) unit directions of the frame starting at t0_s (boresight -z, x forward).

    Each laser traces the complex p(t) = (e^{i w1 t} + e^{i w2 t}) / 2 (|p| <= 1) scaled to the half field
    of view; the prism rates are incommensurate, so the rosette never repeats and coverage grows as frames
    accumulate.
    """
    n = max(1, int(round(sensor.points_per_frame * azimuth_scale / sensor.lasers)))
    t = t0_s + np.arange(n) / (n * sensor.rate_hz)
    w1, w2 = 2 * np.pi * np.asarray(sensor.prism_hz)
    p = 0.5 * (np.exp(1j * w1 * t) + np.exp(1j * w2 * t))
    half = np.radians(np.asarray(sensor.fov_deg)) / 2
    offsets = np.radians(sensor.laser_spacing_deg) * (np.arange(sensor.lasers) - (sensor.lasers - 1) / 2)
    u = (p.real[None, :] * (half[0] - offsets.max()) + offsets[:, None]).ravel()  # angle off boresight along x
    v = np.tile(p.imag * half[1], sensor.lasers)                                # ... along y
    dirs = np.stack([np.tan(u), np.tan(v), -np.ones_like(u)], -1)
    return dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


def measure(ranges: np.ndarray, reflectance: np.ndarray, cos_incidence: np.ndarray, dirs: np.ndarray,
            sensor: Sensor, noise_scale: float, dropout_prob: float, rng: np.random.Generator) -> np.ndarray:
    """Ray-cast hits -> (M, 4) float32 sensor-frame x, y, z, intensity.

    ranges: (R,) m, inf where the ray hit nothing; reflectance, cos_incidence: (R,) of the hit surface;
    dirs: (R, 3) sensor-frame unit directions. Returns beyond max range, inside min range or dropped
    (probability dropout_prob + 0.3 (r / max_range)^4) are removed, and so are 90 % of the returns in an
    azimuth band of 2-8 deg in half of the scans (lost packets, a mast or rack in the way). Intensity =
    reflectance * (0.6 + 0.4 |cos|) * (1 + 10 % noise), in [0, 0.99] with 0.01 steps; a share
    0.14 (1 - reflectance) of returns reads 0, as weak returns do in real scans (the six real KITTI scans:
    mean intensity 0.29, 10 % zeros).
    """
    r = ranges + rng.normal(0.0, sensor.range_noise_m * noise_scale, ranges.shape)
    frac = np.minimum(r / sensor.max_range_m, 1.0)
    keep = np.isfinite(ranges) & (r >= sensor.min_range_m) & (r <= sensor.max_range_m)
    keep &= rng.random(ranges.shape) >= dropout_prob + 0.3 * frac ** 4
    if rng.random() < 0.5:
        az = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
        start, width = rng.uniform(-180.0, 180.0), rng.uniform(2.0, 8.0)
        band = np.mod(az - start, 360.0) < width
        keep &= ~band | (rng.random(ranges.shape) >= 0.9)
    intensity = reflectance * (0.6 + 0.4 * cos_incidence) * (1.0 + 0.1 * rng.standard_normal(ranges.shape))
    intensity = np.where(rng.random(ranges.shape) < 0.14 * (1.0 - reflectance), 0.0, intensity)
    intensity = np.round(np.clip(intensity, 0.0, 0.99), 2)
    out = np.concatenate([dirs[keep] * r[keep, None], intensity[keep, None]], axis=1)
    return out.astype(np.float32)
