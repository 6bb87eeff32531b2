"""Trajectories of the synthetic world: a closed route per environment, driven in sessions.

Every environment has one closed centreline (roads, walkways, trails, a flight circuit). A session
(= one sequence) starts somewhere on it and follows legs: a number of laps in either direction at a lateral
offset (a lane, a side of a path, a flight line). Legs are chained with a U-turn, so one sequence revisits
its own places (same direction after a lap, opposite direction after a U-turn) and every session revisits
the others' places, which is what loop-closure mining and evaluation need (paper Sec. IV-B, V-E). A U-turn
is an arc towards the new lane that turns the heading by pi.

Frames are taken at a fixed spacing of progress along the driven path: travel, or TURN_M_PER_RAD per
radian of heading where that is more (U-turns, tight corners), so LiDAR odometry can follow the turn. Times
follow the platform's speed over that progress and are whole sensor periods (a saved frame is one of the
sensor's 10 Hz scans). Poses: world <- sensor,
R = Rz(yaw) Ry(pitch) Rx(roll), x forward, y left, z up.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from datasets.synthetic.scene import Ground


@dataclass(frozen=True)
class RouteShape:
    perimeter_m: float  # loop length at length_scale 1, m
    aspect: float       # x / y semi-axis ratio of the base superellipse
    squareness: float   # superellipse exponent: 2 = ellipse, larger = rounded rectangle (street blocks)
    wobble: float       # relative amplitude of random radial bends (0 = the plain superellipse)


@dataclass(frozen=True)
class Leg:
    laps: float       # loop fraction travelled
    direction: int    # +1 along the centreline, -1 against it
    offset_m: float   # lateral offset to the left of the travel direction, m (negative: keep right)


@dataclass(frozen=True)
class SessionPlan:
    start: float              # loop fraction where the sequence starts
    legs: tuple[Leg, ...]
    wander_m: float = 0.0     # std of a slow lateral wander added to the offset, m
    extra_height_m: float = 0.0  # session's change of mount height / flight altitude, m


@dataclass(frozen=True)
class Motion:
    speed_mps: float
    speed_jitter: float       # relative std of slow speed changes
    mount_height_m: float     # sensor above ground (aerial: flight altitude above the route's mean ground)
    terrain_follow: bool      # roll / pitch follow the ground slope (wheeled platforms)
    hold_altitude: bool       # z = constant altitude over the route's mean ground (UAV), not ground + mount
    attitude_std_deg: tuple[float, float, float]  # random roll, pitch, yaw on top of the heading, deg
    height_std_m: float       # random height jitter, m
    jitter_wavelength_m: float  # travel over which the random attitude changes, m


class Loop:
    """A closed centreline sampled uniformly in arc length, queried at any (unbounded) arc length s."""

    def __init__(self, xy: np.ndarray):
        seg = np.linalg.norm(np.diff(np.vstack([xy, xy[:1]]), axis=0), axis=1)
        self.perimeter = float(seg.sum())
        self.s = np.r_[0.0, np.cumsum(seg)[:-1]]
        self.xy = xy
        fwd = np.roll(xy, -1, axis=0) - np.roll(xy, 1, axis=0)
        self._angle = np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))
        # A simple closed curve turns by exactly +-2 pi per lap.
        self._turn = 2 * np.pi * np.round((self._angle[-1] - self._angle[0]) / (2 * np.pi))

    def _interp(self, s: np.ndarray, values: np.ndarray) -> np.ndarray:
        grid = np.r_[self.s, self.perimeter]
        return np.interp(np.mod(s, self.perimeter), grid, np.r_[values, values[:1]])

    def point(self, s: np.ndarray) -> np.ndarray:
        """(n, 2) centreline positions."""
        return np.stack([self._interp(s, self.xy[:, 0]), self._interp(s, self.xy[:, 1])], 1)

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Tangent direction (rad), continuous in s across laps."""
        s = np.asarray(s, np.float64)
        lap = np.floor(s / self.perimeter)
        grid = np.r_[self.s, self.perimeter]
        return np.interp(s - lap * self.perimeter, grid, np.r_[self._angle, self._angle[0] + self._turn]) \
            + lap * self._turn


def make_loop(shape: RouteShape, length_scale: float, rng: np.random.Generator, step_m: float = 0.25) -> Loop:
    """A random closed route of perimeter shape.perimeter_m * length_scale, centred on the origin."""
    theta = np.linspace(0, 2 * np.pi, 4096, endpoint=False)
    c, s = np.cos(theta), np.sin(theta)
    p = 2.0 / shape.squareness
    xy = np.stack([shape.aspect * np.sign(c) * np.abs(c) ** p, np.sign(s) * np.abs(s) ** p], 1)
    orders = np.arange(2, 6)
    radial = 1 + shape.wobble * (rng.uniform(0.5, 1.0, 4) / orders * np.cos(
        orders * theta[:, None] + rng.uniform(0, 2 * np.pi, 4))).sum(1)
    closed = np.vstack([xy, xy[:1]]) * radial[np.r_[np.arange(len(theta)), 0], None]
    cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))]
    scale = shape.perimeter_m * length_scale / cum[-1]
    closed, cum = closed * scale, cum * scale
    # Resample uniformly in arc length.
    n = max(16, int(np.ceil(cum[-1] / step_m)))
    s_new = np.linspace(0, cum[-1], n, endpoint=False)
    return Loop(np.stack([np.interp(s_new, cum, closed[:, 0]), np.interp(s_new, cum, closed[:, 1])], 1))


def smooth_noise(s: np.ndarray, std: float, wavelength_m: float, rng: np.random.Generator,
                 terms: int = 6) -> np.ndarray:
    """A smooth random process of arc length s (m): sum of sinusoids, wavelengths 0.5-2 x wavelength_m."""
    lam = wavelength_m * rng.uniform(0.5, 2.0, terms)
    phase = rng.uniform(0, 2 * np.pi, terms)
    amp = std * np.sqrt(2.0 / terms)
    return amp * np.sin(2 * np.pi * np.asarray(s)[:, None] / lam + phase).sum(1)


# Progress per radian of heading in a U-turn: 10 degrees count as the default 2 m frame spacing (18 frames per
# U-turn). Frames taken by travel alone flipped the heading between two scans, and KISS-ICP lost track at
# every U-turn; measured on campus test session 1, it loses track with 15 degree steps and follows 10 (0.37 m
# error after 700 m).
TURN_M_PER_RAD = 2.0 / np.radians(10.0)


def _turn(p0: np.ndarray, h0: float, p1: np.ndarray, step_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """A U-turn from (p0, heading h0) to p1, facing back: (K + 2, 2) positions and headings, ends included."""
    fwd = np.array([np.cos(h0), np.sin(h0)])
    d = p1 - p0
    side = 1.0 if fwd[0] * d[1] - fwd[1] * d[0] >= 0 else -1.0  # turn towards the new lane
    u = np.linspace(0.0, 1.0, int(np.ceil(np.pi / step_rad)) + 1)
    bulge = max(np.linalg.norm(d) / 2, 1.0)
    xy = p0 + d * ((1 - np.cos(np.pi * u)) / 2)[:, None] + fwd * (bulge * np.sin(np.pi * u))[:, None]
    return xy, h0 + side * np.pi * u


def _progress(xy: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(K - 1,) progress per step (m): travel, or TURN_M_PER_RAD per radian of heading where that is more."""
    return np.maximum(np.linalg.norm(np.diff(xy, axis=0), axis=1), np.abs(np.diff(heading)) * TURN_M_PER_RAD)


def driven_path(loop: Loop, plan: SessionPlan, rng: np.random.Generator,
                step_m: float = 0.2) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense (K, 2) positions, (K,) headings and (K,) progress (m) of a session's path, legs chained by
    U-turns."""
    xy_parts, heading_parts = [], []
    s0, done = plan.start * loop.perimeter, 0.0
    for leg in plan.legs:
        along = np.arange(0.0, leg.laps * loop.perimeter + step_m / 2, step_m)
        s = s0 + leg.direction * along
        along = along + done
        done = along[-1]
        offset = leg.direction * (leg.offset_m + smooth_noise(along, plan.wander_m, 15.0, rng))
        angle = loop.heading(s)
        normal = np.stack([-np.sin(angle), np.cos(angle)], 1)
        xy = loop.point(s) + offset[:, None] * normal
        heading = angle + (np.pi if leg.direction < 0 else 0.0)
        if xy_parts:
            txy, th = _turn(xy_parts[-1][-1], heading_parts[-1][-1], xy[0], np.radians(3.0))
            heading = heading - 2 * np.pi * np.round((heading[0] - th[-1]) / (2 * np.pi))
            xy_parts.append(txy[1:-1])
            heading_parts.append(th[1:-1])
        xy_parts.append(xy)
        heading_parts.append(heading)
        s0 = s[-1]
    xy, heading = np.concatenate(xy_parts), np.concatenate(heading_parts)
    return xy, heading, np.r_[0.0, np.cumsum(_progress(xy, heading))]


def frames_along(xy: np.ndarray, heading: np.ndarray, progress: np.ndarray, spacing_m: float
                 ) -> tuple[np.ndarray, ...]:
    """Positions (N, 2), headings (N,) and progress (N,) every spacing_m of progress along a dense path."""
    s = np.arange(0.0, progress[-1] + 1e-9, spacing_m)
    pos = np.stack([np.interp(s, progress, xy[:, 0]), np.interp(s, progress, xy[:, 1])], 1)
    return pos, np.interp(s, progress, heading), s


def frame_times(travelled: np.ndarray, motion: Motion, rate_hz: float, spacing_m: float,
                rng: np.random.Generator) -> np.ndarray:
    """(N,) s: time to cover each spacing at the (jittered) speed, floored to whole sensor periods.

    The speed is capped at 0.95 spacing * rate so consecutive saved frames are always distinct scans.
    """
    v = motion.speed_mps * (1 + smooth_noise(travelled, motion.speed_jitter, 40.0, rng))
    v = np.clip(v, 0.3 * motion.speed_mps, 0.95 * spacing_m * rate_hz)
    t = np.r_[0.0, np.cumsum(np.diff(travelled) / v[1:])]
    return np.floor(t * rate_hz + 1e-9) / rate_hz


def frame_poses(pos: np.ndarray, heading: np.ndarray, travelled: np.ndarray, motion: Motion, plan: SessionPlan,
                ground: Ground, route_ground_m: float, rng: np.random.Generator) -> np.ndarray:
    """(N, 4, 4) world <- sensor poses at the frame positions."""
    n = len(pos)
    wl = motion.jitter_wavelength_m
    roll, pitch, yaw = (np.radians(smooth_noise(travelled, sd, wl, rng)) for sd in motion.attitude_std_deg)
    yaw = yaw + heading
    z_jitter = smooth_noise(travelled, motion.height_std_m, wl, rng)
    base = route_ground_m if motion.hold_altitude else ground.height(pos[:, 0], pos[:, 1])
    z = base + motion.mount_height_m + plan.extra_height_m + z_jitter
    if motion.terrain_follow:
        gx, gy = ground.gradient(pos[:, 0], pos[:, 1])
        fwd, left = np.stack([np.cos(heading), np.sin(heading)]), np.stack([-np.sin(heading), np.cos(heading)])
        pitch = pitch - np.arctan(gx * fwd[0] + gy * fwd[1])  # uphill: nose up (negative pitch about y)
        roll = roll + np.arctan(gx * left[0] + gy * left[1])  # ground rising to the left: left side up
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_euler('ZYX', np.stack([yaw, pitch, roll], 1)).as_matrix()
    poses[:, :3, 3] = np.column_stack([pos, z])
    return poses
