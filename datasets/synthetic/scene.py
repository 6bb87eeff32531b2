"""Geometry of a synthetic scene: a ground height field plus analytic primitives (boxes, cylinders, ellipsoids).

Representation chosen so ray casting stays vectorised in numpy (see raycast.py):
- Ground: a regular grid of heights (bilinear between nodes) with a per-node reflectance; reflectance 0 marks
  water, which returns nothing. Its Lipschitz bound `slope` (max |grad z|) lets rays sphere-trace it.
- Boxes: vertical prisms with a yaw (buildings, walls, rails, car bodies), solid.
- Cylinders: vertical (tree trunks, poles), solid.
- Ellipsoids: yawed, with an extinction coefficient (1/m): foliage is partially transparent (a ray entering
  it is stopped after an exponentially distributed depth, Beer-Lambert), inf is a solid body (rocks).
- Timed boxes: boxes present only during a window of session time (parked cars that leave or arrive while
  the session runs); they are cast per frame with the moving objects (traffic.py), not with the static scene.
Every primitive carries a surface reflectance in [0, 1]. World frame: x east, y north, z up, metres.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import maximum_filter


@dataclass
class Ground:
    origin: np.ndarray   # (2,) world x, y of node [0, 0], m
    cell_m: float        # node spacing, m
    z: np.ndarray        # (H, W) heights, m; node [i, j] sits at origin + (j, i) * cell_m
    reflectance: np.ndarray  # (H, W) in [0, 1]; 0 = no return (water)
    tile_cells: int = 8  # tiles of the local slope bound, in cells
    slope: float = field(init=False)  # Lipschitz bound of the whole bilinear surface, m/m
    # Per cell: bilinear coefficients a, b, c, d of z = a + b u + c v + d u v (u, v in [0, 1]) and the slope
    # bound of its tile's 3 x 3 tile neighbourhood; (H-1) * (W-1) rows, gathered in one read per query.
    _coef: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        z = self.z
        # Within a bilinear cell |dz/dx| <= the larger |x-difference| of its two x edges / cell (same for y).
        dx = np.abs(np.diff(z, axis=1))
        dy = np.abs(np.diff(z, axis=0))
        cell = np.hypot(np.maximum(dx[:-1], dx[1:]), np.maximum(dy[:, :-1], dy[:, 1:])) / self.cell_m
        self.slope = float(cell.max(initial=0.0))
        k = self.tile_cells
        ht, wt = -(-cell.shape[0] // k), -(-cell.shape[1] // k)
        padded = np.zeros((ht * k, wt * k))
        padded[:cell.shape[0], :cell.shape[1]] = cell
        tiles = padded.reshape(ht, k, wt, k).max(axis=(1, 3))
        # A step of at most one tile from anywhere in a tile stays inside its 3 x 3 neighbourhood.
        bound = np.repeat(np.repeat(maximum_filter(tiles, size=3, mode='nearest'), k, 0), k, 1)
        z00, z01, z10, z11 = z[:-1, :-1], z[:-1, 1:], z[1:, :-1], z[1:, 1:]
        self._coef = np.stack([z00, z01 - z00, z10 - z00, z11 - z01 - z10 + z00,
                               bound[:cell.shape[0], :cell.shape[1]]], -1).reshape(-1, 5)

    @property
    def tile_m(self) -> float:
        return self.tile_cells * self.cell_m

    def surface(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, ...]:
        """Height, dz/dx, dz/dy and the slope bound valid within one tile, at world x, y (clamped to the grid)."""
        h, w = self.z.shape
        u = np.clip((np.asarray(x, np.float64) - self.origin[0]) / self.cell_m, 0, w - 1.000001)
        v = np.clip((np.asarray(y, np.float64) - self.origin[1]) / self.cell_m, 0, h - 1.000001)
        j, i = u.astype(np.intp), v.astype(np.intp)
        u -= j
        v -= i
        a, b, c, d, bound = self._coef[i * (w - 1) + j].T
        return a + b * u + (c + d * u) * v, (b + d * v) / self.cell_m, (c + d * u) / self.cell_m, bound

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear ground height at world x, y (clamped to the grid edge outside it), m."""
        return self.surface(x, y)[0]

    def gradient(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dz/dx, dz/dy) of the bilinear surface at world x, y."""
        return self.surface(x, y)[1:3]

    def reflectance_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Reflectance of the nearest grid node."""
        h, w = self.z.shape
        j = np.clip(np.rint((x - self.origin[0]) / self.cell_m), 0, w - 1).astype(np.intp)
        i = np.clip(np.rint((y - self.origin[1]) / self.cell_m), 0, h - 1).astype(np.intp)
        return self.reflectance[i, j]


@dataclass
class Boxes:
    center: np.ndarray  # (K, 2) x, y, m
    half: np.ndarray    # (K, 2) half length along the box's own x and y, m
    yaw: np.ndarray     # (K,) rad
    z: np.ndarray       # (K, 2) bottom, top, m
    reflectance: np.ndarray  # (K,)


@dataclass
class Cylinders:
    center: np.ndarray  # (K, 2)
    radius: np.ndarray  # (K,)
    z: np.ndarray       # (K, 2) bottom, top
    reflectance: np.ndarray


@dataclass
class Ellipsoids:
    center: np.ndarray      # (K, 3)
    axes: np.ndarray        # (K, 3) semi-axes along the yawed x, y and z, m
    yaw: np.ndarray         # (K,)
    extinction: np.ndarray  # (K,) 1/m; inf = solid
    reflectance: np.ndarray


@dataclass
class Scene:
    ground: Ground
    boxes: Boxes
    cylinders: Cylinders
    ellipsoids: Ellipsoids
    timed: Boxes | None = None         # boxes present in a window of session time only
    windows: np.ndarray | None = None  # (K, 2) their [from, until) session times, s


def empty_boxes() -> Boxes:
    return Boxes(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0))


def objects_scene(ground: Ground, boxes: Boxes) -> Scene:
    """A scene of boxes only (no cylinders, no ellipsoids) over a ground: what changes at one instant."""
    return Scene(ground, boxes, Cylinders(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 2)), np.zeros(0)),
                 Ellipsoids(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0)))


class SceneBuilder:
    """Collects primitives in batches (each call adds K objects as arrays) and freezes them into a Scene."""

    def __init__(self, ground: Ground, horizon_s: float = 0.0):
        self.ground = ground
        self.horizon_s = horizon_s  # the session's duration, s: the range of the timed boxes' windows
        self._boxes: list[tuple[np.ndarray, ...]] = []
        self._timed: list[tuple[np.ndarray, ...]] = []
        self._cylinders: list[tuple[np.ndarray, ...]] = []
        self._ellipsoids: list[tuple[np.ndarray, ...]] = []

    @staticmethod
    def _add(store: list[tuple[np.ndarray, ...]], arrays: tuple) -> None:
        k = len(arrays[0])
        if k:
            store.append(tuple(np.asarray(a, np.float64).reshape(k, -1) for a in arrays))

    def add_boxes(self, center: np.ndarray, half: np.ndarray, yaw: np.ndarray, z: np.ndarray,
                  reflectance: np.ndarray, windows: np.ndarray | None = None) -> None:
        """K boxes: center (K, 2), half (K, 2), yaw (K,), z (K, 2) bottom / top, reflectance (K,); with
        windows (K, 2) [from, until) session seconds they are timed boxes, present only then."""
        if windows is None:
            self._add(self._boxes, (center, half, yaw, z, reflectance))
        else:
            self._add(self._timed, (center, half, yaw, z, reflectance, windows))

    def add_cylinders(self, center: np.ndarray, radius: np.ndarray, z: np.ndarray, reflectance: np.ndarray) -> None:
        """K vertical cylinders: center (K, 2), radius (K,), z (K, 2), reflectance (K,)."""
        self._add(self._cylinders, (center, radius, z, reflectance))

    def add_ellipsoids(self, center: np.ndarray, axes: np.ndarray, yaw: np.ndarray, extinction: np.ndarray,
                       reflectance: np.ndarray) -> None:
        """K ellipsoids: center (K, 3), axes (K, 3), yaw (K,), extinction (K,) 1/m, reflectance (K,)."""
        self._add(self._ellipsoids, (center, axes, yaw, extinction, reflectance))

    @staticmethod
    def _stack(parts: list[tuple[np.ndarray, ...]], widths: tuple[int, ...]) -> list[np.ndarray]:
        if not parts:
            return [np.zeros((0, w)) if w > 1 else np.zeros(0) for w in widths]
        cols = [np.concatenate([p[k] for p in parts]) for k in range(len(widths))]
        return [c if w > 1 else c[:, 0] for c, w in zip(cols, widths)]

    def build(self) -> Scene:
        *timed, windows = self._stack(self._timed, (2, 2, 1, 2, 1, 2))
        return Scene(self.ground,
                     Boxes(*self._stack(self._boxes, (2, 2, 1, 2, 1))),
                     Cylinders(*self._stack(self._cylinders, (2, 1, 2, 1))),
                     Ellipsoids(*self._stack(self._ellipsoids, (3, 3, 1, 1, 1))),
                     Boxes(*timed), windows)
