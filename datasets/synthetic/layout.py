"""Where things go in a synthetic environment: world extent, terrain, route corridor, sections, placement.

The world is the route's bounding box plus a margin. The ground is smooth hills plus fine roughness
(random fields with a Gaussian spectrum), flattened and cleared along the route corridor (road, walkway,
trail). Objects are placed relative to the route: `along` puts them at lateral offsets on either side,
`scatter` spreads them by area in a band of route distance; both avoid the corridor and the footprints
already claimed. The loop is cut into sections of different character (village / highway, lawn / shrubs),
so that places along one route look different from each other.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from datasets.synthetic.route import Loop
from datasets.synthetic.scene import Ground


@dataclass(frozen=True)
class Terrain:
    hill_amp_m: float         # std of the large-scale relief, m
    hill_wavelength_m: float  # its correlation length, m
    rough_amp_m: float        # std of the fine roughness off the corridor, m
    rough_wavelength_m: float
    corridor_half_m: float    # half width of the cleared, flattened road / path, m
    corridor_refl: float      # reflectance of the corridor surface (asphalt ~0.1, gravel ~0.3)
    ground_refl: float        # mean reflectance off the corridor (grass, soil, leaf litter)
    # Water (no returns): a band at lateral offsets (near, far) m left of the route over a loop fraction.
    water: tuple[float, float, float, float] | None = None  # (near_m, far_m, start_frac, end_frac)
    cell_m: float = 0.5


def noise_field(shape: tuple[int, int], cell_m: float, wavelength_m: float, rng: np.random.Generator) -> np.ndarray:
    """Zero-mean, unit-std random field on a grid, correlation length ~wavelength_m (Gaussian spectrum)."""
    white = rng.standard_normal(shape)
    fy = np.fft.fftfreq(shape[0], cell_m)[:, None]
    fx = np.fft.rfftfreq(shape[1], cell_m)[None, :]
    spectrum = np.fft.rfft2(white) * np.exp(-0.5 * (fx ** 2 + fy ** 2) * (np.pi * wavelength_m) ** 2)
    field = np.fft.irfft2(spectrum, s=shape)
    return (field - field.mean()) / max(field.std(), 1e-12)


class Layout:
    """The static frame of one environment: route, world bounds, ground, sections and claimed footprints."""

    def __init__(self, loop: Loop, terrain: Terrain, margin_m: float, sections: tuple[str, ...],
                 section_m: float, rng: np.random.Generator):
        self.loop = loop
        self.terrain = terrain
        self._tree = cKDTree(loop.xy)
        lo, hi = loop.xy.min(0) - margin_m, loop.xy.max(0) + margin_m
        self.bounds = np.array([lo, hi])  # (2, 2): [[xmin, ymin], [xmax, ymax]]
        self.ground = self._make_ground(rng)
        # Sections: consecutive pieces of the loop of about equal length (+-30 %), types cycled from a random
        # start.
        n = max(1, int(round(loop.perimeter / section_m)))
        cuts = (np.arange(1, n) + rng.uniform(-0.3, 0.3, n - 1)) / n
        self._section_edges = np.r_[0.0, cuts, 1.0] * loop.perimeter
        start = int(rng.integers(len(sections)))
        self._section_types = [sections[(start + k) % len(sections)] for k in range(n)]
        self._claimed_xy = np.zeros((0, 2))
        self._claimed_r = np.zeros(0)

    def route_distance(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distance (m) from points (n, 2) to the centreline, and the arc length of the nearest point."""
        dist, idx = self._tree.query(xy)
        return dist, self.loop.s[idx]

    def _make_ground(self, rng: np.random.Generator) -> Ground:
        t = self.terrain
        size = np.ceil((self.bounds[1] - self.bounds[0]) / t.cell_m).astype(int) + 1
        shape = (int(size[1]), int(size[0]))
        hills = t.hill_amp_m * noise_field(shape, t.cell_m, t.hill_wavelength_m, rng)
        rough = t.rough_amp_m * noise_field(shape, t.cell_m, t.rough_wavelength_m, rng)
        shade = noise_field(shape, t.cell_m, 3.0, rng)
        ys, xs = np.mgrid[0:shape[0], 0:shape[1]] * t.cell_m
        nodes = np.stack([xs.ravel() + self.bounds[0, 0], ys.ravel() + self.bounds[0, 1]], 1)
        dist, idx = self._tree.query(nodes)
        dist, idx = dist.reshape(shape), idx.reshape(shape)
        # The road follows the hills along its length but is level across, blended into the terrain.
        natural = Ground(self.bounds[0], t.cell_m, hills, np.ones(shape))
        profile = natural.height(self.loop.xy[:, 0], self.loop.xy[:, 1])
        k = max(1, int(10.0 / max(self.loop.perimeter / len(profile), 1e-6)))
        profile = np.convolve(np.pad(profile, k, mode='wrap'), np.ones(2 * k + 1) / (2 * k + 1), 'valid')  # closed loop
        blend = np.clip((dist - t.corridor_half_m) / 4.0, 0, 1)
        blend = blend * blend * (3 - 2 * blend)  # smoothstep
        z = profile[idx] * (1 - blend) + (hills + rough) * blend
        refl = np.where(dist < t.corridor_half_m, t.corridor_refl, t.ground_refl * (1 + 0.15 * shade))
        if t.water is not None:
            near, far, a, b = t.water
            s_near = self.loop.s[idx] / self.loop.perimeter
            angle = self.loop.heading(self.loop.s[idx])
            rel = nodes.reshape(shape + (2,)) - self.loop.xy[idx]
            left = -np.sin(angle) * rel[..., 0] + np.cos(angle) * rel[..., 1]
            wet = (left > near) & (left < far) & (s_near >= a) & (s_near <= b)
            z = np.where(wet, z - 0.6, z)
            refl = np.where(wet, 0.0, refl)
        return Ground(self.bounds[0].copy(), t.cell_m, z, np.clip(refl, 0.0, 1.0))

    def section_of(self, s: np.ndarray) -> np.ndarray:
        """Section type (str array) at arc lengths s."""
        k = np.searchsorted(self._section_edges, np.mod(s, self.loop.perimeter), 'right') - 1
        return np.asarray(self._section_types)[np.clip(k, 0, len(self._section_types) - 1)]

    def free(self, xy: np.ndarray, radius: np.ndarray | float, clear_route: bool = True) -> np.ndarray:
        """(n,) bool: circles (xy, radius) inside the world, on dry ground, clear of claimed footprints and
        (clear_route) of the corridor."""
        radius = np.broadcast_to(np.asarray(radius, np.float64), (len(xy),))
        ok = (xy >= self.bounds[0]).all(1) & (xy <= self.bounds[1]).all(1)
        ok &= self.ground.reflectance_at(xy[:, 0], xy[:, 1]) > 0
        if clear_route:
            ok &= self.route_distance(xy)[0] - radius > self.terrain.corridor_half_m + 0.3
        if len(self._claimed_r) and len(xy):
            i, j = _overlaps(xy, radius, self._claimed_xy, self._claimed_r)
            ok[i] = False
        return ok

    def claim(self, xy: np.ndarray, radius: np.ndarray | float, rng: np.random.Generator,
              clear_route: bool = True) -> np.ndarray:
        """Accept free circles that overlap no claimed footprint; among mutually overlapping candidates only
        the one of highest random priority survives. Returns the kept mask (n,) and claims those footprints."""
        radius = np.broadcast_to(np.asarray(radius, np.float64), (len(xy),)).copy()
        kept = self.free(xy, radius, clear_route)
        if kept.sum() > 1:
            idx = np.flatnonzero(kept)
            priority = rng.permutation(len(idx))
            i, j = _overlaps(xy[idx], radius[idx], xy[idx], radius[idx])
            loser = np.where(priority[i] < priority[j], i, j)[i != j]
            kept[idx[loser]] = False
        self._claimed_xy = np.vstack([self._claimed_xy, xy[kept]])
        self._claimed_r = np.r_[self._claimed_r, radius[kept]]
        return kept

    def along(self, rng: np.random.Generator, spacing_m: float, offset_m: tuple[float, float],
              sections: tuple[str, ...] | None = None, sides: tuple[int, ...] = (1, -1), jitter: float = 0.35
              ) -> tuple[np.ndarray, np.ndarray]:
        """Candidate positions (n, 2) and road-aligned yaws (n,) every ~spacing_m on each side of the route
        (jitter: random shift along the route, in spacings)."""
        xy_parts, yaw_parts = [], []
        n = max(1, int(round(self.loop.perimeter / spacing_m)))
        for side in sides:
            s = (np.arange(n) + rng.uniform(-jitter, jitter, n) + rng.uniform()) * (self.loop.perimeter / n)
            off = rng.uniform(*offset_m, n)
            angle = self.loop.heading(s)
            normal = np.stack([-np.sin(angle), np.cos(angle)], 1)
            xy = self.loop.point(s) + (side * off)[:, None] * normal
            keep = np.ones(n, bool) if sections is None else np.isin(self.section_of(s), sections)
            xy_parts.append(xy[keep])
            yaw_parts.append(angle[keep])
        return np.concatenate(xy_parts), np.concatenate(yaw_parts)

    def scatter(self, rng: np.random.Generator, density_per_m2: float, band_m: tuple[float, float],
                sections: tuple[str, ...] | None = None) -> np.ndarray:
        """Uniform random positions (n, 2) with route distance in band_m, density_per_m2 over the world."""
        area = float(np.prod(self.bounds[1] - self.bounds[0]))
        xy = rng.uniform(self.bounds[0], self.bounds[1], (rng.poisson(density_per_m2 * area), 2))
        dist, s = self.route_distance(xy)
        keep = (dist >= band_m[0]) & (dist <= band_m[1])
        if sections is not None:
            keep &= np.isin(self.section_of(s), sections)
        return xy[keep]


def _overlaps(xy_a: np.ndarray, r_a: np.ndarray, xy_b: np.ndarray, r_b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i into a, j into b) of overlapping circles."""
    pairs = cKDTree(xy_a).sparse_distance_matrix(cKDTree(xy_b), r_a.max() + r_b.max(), output_type='ndarray')
    hit = pairs['v'] < r_a[pairs['i']] + r_b[pairs['j']]
    return pairs['i'][hit], pairs['j'][hit]
