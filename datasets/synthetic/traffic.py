"""What moves while a session runs: traffic and pedestrians along the route, and the timed parked cars.

Real revisits are never of the same scene: cars drive past, people walk by, a parked car has left. These
objects are not part of the static scene (raycast.RayCaster is built once per session); at each frame the
ones present near the sensor are gathered into a small caster of their own (`frame_caster`) and cast with
the static scene (RayCaster.cast(extra=...)), so the nearest hit of either wins.

Movers travel along the route's centreline at a constant speed from a random start, in either direction, at
a lateral offset to the left of their travel direction (negative: keep right), like the ego platform
(route.driven_path). Each is one box: cars 4.4 x 1.8 x 1.5 m, people 0.5 x 0.4 x 1.6-1.9 m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets.synthetic.raycast import RayCaster
from datasets.synthetic.route import Loop
from datasets.synthetic.scene import Boxes, Ground, Scene, objects_scene

_CLEAR_M = 4.0  # movers closer than this to the sensor are left out: never inside the ego vehicle


@dataclass(frozen=True)
class TrafficSpec:
    cars_per_km: float = 0.0                   # moving cars per km of route, both directions together
    car_speed_mps: tuple[float, float] = (5.0, 12.0)
    car_offset_m: tuple[float, float] = (-2.0, -1.5)    # lateral offset left of travel direction, m
    people_per_km: float = 0.0
    people_speed_mps: tuple[float, float] = (0.8, 1.6)
    people_offset_m: tuple[float, float] = (-3.0, 3.0)


@dataclass(frozen=True)
class Movers:
    s0: np.ndarray        # (K,) arc length at session time 0, m
    velocity: np.ndarray  # (K,) signed speed along the centreline, m/s
    offset: np.ndarray    # (K,) lateral offset left of the travel direction, m
    half: np.ndarray      # (K, 2) half length and width, m
    height: np.ndarray    # (K,) m
    reflectance: np.ndarray  # (K,)


def draw_movers(spec: TrafficSpec, perimeter_m: float, rng: np.random.Generator) -> Movers:
    """The session's cars and pedestrians, with sizes and paths."""
    n_car = rng.poisson(spec.cars_per_km * perimeter_m / 1000.0)
    n_ppl = rng.poisson(spec.people_per_km * perimeter_m / 1000.0)
    n = n_car + n_ppl
    car = np.arange(n) < n_car
    speed = np.where(car, rng.uniform(*spec.car_speed_mps, n), rng.uniform(*spec.people_speed_mps, n))
    direction = np.where(rng.random(n) < 0.5, 1.0, -1.0)
    offset = np.where(car, rng.uniform(*spec.car_offset_m, n), rng.uniform(*spec.people_offset_m, n))
    half = np.where(car[:, None], np.stack([rng.uniform(2.0, 2.45, n), rng.uniform(0.85, 0.97, n)], 1),
                    np.stack([np.full(n, 0.25), np.full(n, 0.2)], 1))
    height = np.where(car, rng.uniform(1.4, 1.6, n), rng.uniform(1.6, 1.9, n))
    refl = np.where(car, rng.uniform(0.2, 0.9, n), rng.uniform(0.2, 0.5, n))
    return Movers(rng.uniform(0.0, perimeter_m, n), speed * direction, offset, half, height, refl)


def mover_boxes(movers: Movers, loop: Loop, ground: Ground, time_s: float) -> Boxes:
    """Boxes of every mover at session time time_s (yaw along its travel direction)."""
    s = movers.s0 + movers.velocity * time_s
    angle = loop.heading(s)
    normal = np.stack([-np.sin(angle), np.cos(angle)], 1)
    sign = np.sign(movers.velocity)
    xy = loop.point(s) + (sign * movers.offset)[:, None] * normal
    g = ground.height(xy[:, 0], xy[:, 1])
    yaw = angle + np.where(sign < 0, np.pi, 0.0)
    return Boxes(xy, movers.half, yaw, np.stack([g + 0.05, g + movers.height], 1), movers.reflectance)


def _near(boxes: Boxes, origin: np.ndarray, max_range: float) -> np.ndarray:
    d = np.hypot(boxes.center[:, 0] - origin[0], boxes.center[:, 1] - origin[1])
    return (d < max_range + 5.0) & (d > _CLEAR_M)


def _concat(parts: list[Boxes]) -> Boxes:
    return Boxes(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                   ('center', 'half', 'yaw', 'z', 'reflectance')))


def _take(boxes: Boxes, keep: np.ndarray) -> Boxes:
    return Boxes(boxes.center[keep], boxes.half[keep], boxes.yaw[keep], boxes.z[keep], boxes.reflectance[keep])


def frame_caster(scene: Scene, movers: Movers | None, loop: Loop, time_s: float, origin: np.ndarray,
                 max_range: float) -> RayCaster | None:
    """A caster of what is present at time_s within the sensor's range (timed boxes and movers), or None."""
    parts = []
    if scene.timed is not None and len(scene.timed.yaw):
        on = (scene.windows[:, 0] <= time_s) & (time_s < scene.windows[:, 1])
        parts.append(_take(scene.timed, on & _near(scene.timed, origin, max_range)))
    if movers is not None and len(movers.s0):
        boxes = mover_boxes(movers, loop, scene.ground, time_s)
        parts.append(_take(boxes, _near(boxes, origin, max_range)))
    parts = [p for p in parts if len(p.yaw)]
    return RayCaster(objects_scene(scene.ground, _concat(parts))) if parts else None
