"""Composite scene objects built from primitives (scene.py), K at a time, standing on the ground.

Every function takes positions (K, 2) in the world frame, draws its sizes from `rng` and adds primitives to
a SceneBuilder. Bases are sunk below the lowest ground under the footprint so no gap opens on slopes.
Reflectances are LiDAR (905 nm) values: asphalt ~0.1, bark ~0.3, concrete / plaster 0.3-0.5, foliage ~0.5,
car paint 0.2-0.9, metal 0.6.
"""
from __future__ import annotations

import numpy as np

from datasets.synthetic.scene import Ground, SceneBuilder

Range = tuple[float, float]


def _footprint_base(ground: Ground, xy: np.ndarray, half: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Lowest ground height under the centre and four corners of yawed rectangles, minus 0.3 m."""
    c, s = np.cos(yaw), np.sin(yaw)
    heights = [ground.height(xy[:, 0], xy[:, 1])]
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        dx, dy = sx * half[:, 0], sy * half[:, 1]
        heights.append(ground.height(xy[:, 0] + c * dx - s * dy, xy[:, 1] + s * dx + c * dy))
    return np.min(heights, axis=0) - 0.3


def buildings(b: SceneBuilder, xy: np.ndarray, yaw: np.ndarray, rng: np.random.Generator,
              length: Range, depth: Range, height: Range, refl: Range = (0.25, 0.55),
              roof_prob: float = 0.6) -> None:
    """Flat-roofed blocks, some with a smaller stepped storey or roof on top."""
    k = len(xy)
    half = np.stack([rng.uniform(*length, k), rng.uniform(*depth, k)], 1) / 2
    z0 = _footprint_base(b.ground, xy, half, yaw)
    top = z0 + 0.3 + rng.uniform(*height, k)
    r = rng.uniform(*refl, k)
    b.add_boxes(xy, half, yaw, np.stack([z0, top], 1), r)
    roof = rng.random(k) < roof_prob
    b.add_boxes(xy[roof], half[roof] * rng.uniform(0.45, 0.8, (roof.sum(), 2)), yaw[roof],
                np.stack([top[roof], top[roof] + rng.uniform(1.0, 3.0, roof.sum())], 1), r[roof] * 0.8)


def trees(b: SceneBuilder, xy: np.ndarray, rng: np.random.Generator, height: Range, crown_radius: Range,
          trunk_radius: Range, crown_base: Range = (0.3, 0.5), extinction: float = 0.8,
          foliage: float = 1.0, conifer_prob: float = 0.0) -> None:
    """Trunk (cylinder up to the crown centre) and a foliage crown (ellipsoid).

    crown_base: the crown's lower edge as a fraction of the tree height; foliage scales the crown's
    extinction (leaf-off winter < 1 < summer); conifers get slim, tall crowns reaching low.
    """
    k = len(xy)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    h = rng.uniform(*height, k)
    conifer = rng.random(k) < conifer_prob
    base = h * np.where(conifer, rng.uniform(0.1, 0.25, k), rng.uniform(*crown_base, k))
    radius = rng.uniform(*crown_radius, k) * np.where(conifer, 0.55, 1.0)
    centre = g + (base + h) / 2
    b.add_cylinders(xy, rng.uniform(*trunk_radius, k), np.stack([g - 0.3, centre], 1), rng.uniform(0.25, 0.35, k))
    axes = np.stack([radius, radius * rng.uniform(0.8, 1.2, k), (h - base) / 2], 1)
    b.add_ellipsoids(np.column_stack([xy, centre]), axes, rng.uniform(0, np.pi, k),
                     np.full(k, extinction * foliage) * rng.uniform(0.7, 1.3, k), rng.uniform(0.4, 0.6, k))


def bushes(b: SceneBuilder, xy: np.ndarray, rng: np.random.Generator, radius: Range, height: Range,
           extinction: float = 2.0, foliage: float = 1.0, elongation: Range = (1.0, 1.5),
           yaw: np.ndarray | None = None) -> None:
    """Shrubs and hedges: foliage ellipsoids sitting on the ground (elongation > 1 along yaw: hedges)."""
    k = len(xy)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    r = rng.uniform(*radius, k)
    hz = rng.uniform(*height, k) / 2
    yaw = rng.uniform(0, np.pi, k) if yaw is None else yaw
    axes = np.stack([r * rng.uniform(*elongation, k), r, hz], 1)
    b.add_ellipsoids(np.column_stack([xy, g + hz * 0.8]), axes, yaw, np.full(k, extinction * foliage),
                     rng.uniform(0.4, 0.6, k))


def cars(b: SceneBuilder, xy: np.ndarray, yaw: np.ndarray, rng: np.random.Generator,
         windows: np.ndarray | None = None) -> None:
    """Parked cars: a body box on 0.2 m of clearance and a shorter cabin box (timed: present during
    windows (K, 2) of session time only)."""
    k = len(xy)
    length, width = rng.uniform(3.8, 4.9, k), rng.uniform(1.7, 1.95, k)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    paint = rng.uniform(0.2, 0.9, k)
    b.add_boxes(xy, np.stack([length, width], 1) / 2, yaw, np.stack([g + 0.2, g + rng.uniform(0.85, 1.0, k)], 1),
                paint, windows)
    cab = np.stack([length * rng.uniform(0.45, 0.6, k), width * 0.9], 1) / 2
    shift = rng.uniform(-0.3, 0.1, k) * length
    cab_xy = xy + shift[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    b.add_boxes(cab_xy, cab, yaw, np.stack([g + 0.9, g + rng.uniform(1.4, 1.6, k)], 1), paint * 0.7, windows)


def walls(b: SceneBuilder, xy: np.ndarray, yaw: np.ndarray, rng: np.random.Generator, length: Range,
          height: Range, thickness: float = 0.25, clearance_m: float = 0.0, refl: Range = (0.3, 0.5)) -> None:
    """Straight thin boxes along yaw: walls, fences, noise barriers; clearance > 0 lifts them (guard rails)."""
    k = len(xy)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    half = np.stack([rng.uniform(*length, k) / 2, np.full(k, thickness / 2)], 1)
    z0 = np.where(clearance_m > 0, g + clearance_m, _footprint_base(b.ground, xy, half, yaw))
    b.add_boxes(xy, half, yaw, np.stack([z0, g + clearance_m + rng.uniform(*height, k)], 1), rng.uniform(*refl, k))


def poles(b: SceneBuilder, xy: np.ndarray, rng: np.random.Generator, height: Range, radius: float = 0.12,
          refl: float = 0.6) -> None:
    """Lamp posts, sign posts: thin vertical cylinders."""
    k = len(xy)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    b.add_cylinders(xy, np.full(k, radius), np.stack([g - 0.3, g + rng.uniform(*height, k)], 1), np.full(k, refl))


def rocks(b: SceneBuilder, xy: np.ndarray, rng: np.random.Generator, radius: Range) -> None:
    """Boulders and fallen-log stumps: solid, flattened ellipsoids half sunk into the ground."""
    k = len(xy)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    r = rng.uniform(*radius, k)
    axes = np.stack([r, r * rng.uniform(0.6, 1.0, k), r * rng.uniform(0.4, 0.7, k)], 1)
    b.add_ellipsoids(np.column_stack([xy, g]), axes, rng.uniform(0, np.pi, k), np.full(k, np.inf),
                     rng.uniform(0.2, 0.4, k))


def logs(b: SceneBuilder, xy: np.ndarray, rng: np.random.Generator, length: Range, radius: Range) -> None:
    """Fallen trunks lying on the ground: long, thin solid ellipsoids."""
    k = len(xy)
    g = b.ground.height(xy[:, 0], xy[:, 1])
    r = rng.uniform(*radius, k)
    axes = np.stack([rng.uniform(*length, k) / 2, r, r], 1)
    b.add_ellipsoids(np.column_stack([xy, g + 0.5 * r]), axes, rng.uniform(0, np.pi, k), np.full(k, np.inf),
                     rng.uniform(0.25, 0.35, k))
