"""Vectorised ray casting against a Scene (scene.py): first hit range, reflectance and incidence per ray.

One scan is a few 10^4 - 10^5 rays from one origin, so the work is organised per scan:
1. Ground: sphere tracing of the height field. With slope bound L, a ray with unit direction d cannot reach
   the ground before the gap h = z - G(x, y) closes at its fastest rate L |d_xy| - d_z, so stepping by
   h / (L |d_xy| - d_z) never overshoots; rays rising faster than L never hit and are dropped at once.
2. Objects: every primitive has a bounding circle (x, y) and a z range. Rays are sorted by azimuth, each
   primitive takes the contiguous run of rays inside the azimuth interval its circle subtends, and the
   (ray, primitive) pairs are culled by each ray's horizontal reach (its ground hit or max range) and its
   height over the circle. Analytic slab / quadric intersections then run on the surviving pairs only.
3. The nearest hit per ray wins; hits on water (ground reflectance 0) return nothing.
"""
from __future__ import annotations

import functools

import numpy as np

from datasets.synthetic.scene import Boxes, Cylinders, Ellipsoids, Ground, Scene

_FOLIAGE_COS = 0.6  # leaves face every way: a fixed mean incidence factor for foliage returns
_TINY = 1e-12


def _safe(d: np.ndarray) -> np.ndarray:
    """Direction components with exact zeros nudged, so slab divisions give +-inf and never nan."""
    return np.where(np.abs(d) < _TINY, np.where(d < 0, -_TINY, _TINY), d)


def trace_ground(ground: Ground, origin: np.ndarray, dirs: np.ndarray, max_range: float,
                 tol_m: float = 0.01, max_iter: int = 200) -> np.ndarray:
    """(R,) range of the first ground hit, inf if none within max_range.

    Each step is the larger of a safe sphere-tracing step (slope bound of the tile under the ray) and a
    Newton step on the local tangent plane, capped at one tile of horizontal travel. A Newton step that ends
    below the ground is resolved by linear interpolation of the gap, so it costs no extra iteration; it can
    only skip a bump narrower than the step, which the ground's roughness scale (>= 2 m) makes negligible.
    """
    t_hit = np.full(len(dirs), np.inf)
    dxy = np.hypot(dirs[:, 0], dirs[:, 1])
    active = np.flatnonzero(ground.slope * dxy - dirs[:, 2] > 0)  # the others rise faster than any slope
    cap = ground.tile_m / np.maximum(dxy, _TINY)  # range covering one tile horizontally
    t = np.zeros(len(active))
    z, gx, gy, bound = ground.surface(np.full(len(active), origin[0]), np.full(len(active), origin[1]))
    gap = origin[2] - z
    for _ in range(max_iter):
        if active.size == 0:
            break
        d = dirs[active]
        safe = gap / np.maximum(bound * dxy[active] - d[:, 2], _TINY)
        closing = gx * d[:, 0] + gy * d[:, 1] - d[:, 2]
        newton = np.where(closing > 0, gap / np.maximum(closing, _TINY), np.inf)
        step = np.maximum(safe, np.minimum(newton, cap[active]))
        t_new = t + np.minimum(step, max_range + 1.0 - t)
        z, gx, gy, bound = ground.surface(origin[0] + t_new * d[:, 0], origin[1] + t_new * d[:, 1])
        gap_new = origin[2] + t_new * d[:, 2] - z
        crossed = gap_new < tol_m
        t_cross = np.where(gap_new < 0, t + (t_new - t) * gap / np.maximum(gap - gap_new, _TINY), t_new)
        hit = crossed & (t_cross <= max_range)
        t_hit[active[hit]] = t_cross[hit]
        keep = ~crossed & (t_new <= max_range)
        active, t, gap = active[keep], t_new[keep], gap_new[keep]
        z, gx, gy, bound = z[keep], gx[keep], gy[keep], bound[keep]
    return t_hit


def _box_hits(b: Boxes, k: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry range (inf if missed) and |cos| incidence of rays o + t d (d: (n, 3)) on boxes k (n,)."""
    c, s = np.cos(b.yaw[k]), np.sin(b.yaw[k])
    rx, ry = o[0] - b.center[k, 0], o[1] - b.center[k, 1]
    local_o = np.stack([c * rx + s * ry, -s * rx + c * ry, np.full(len(k), o[2])], 1)
    local_d = _safe(np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1))
    lo = np.stack([-b.half[k, 0], -b.half[k, 1], b.z[k, 0]], 1)
    hi = np.stack([b.half[k, 0], b.half[k, 1], b.z[k, 1]], 1)
    t1 = (lo - local_o) / local_d
    t2 = (hi - local_o) / local_d
    near = np.minimum(t1, t2)
    t_in = near.max(axis=1)
    t_out = np.maximum(t1, t2).min(axis=1)
    axis = near.argmax(axis=1)
    cos = np.abs(local_d[np.arange(len(k)), axis])
    return np.where((t_in <= t_out) & (t_in > 0), t_in, np.inf), cos


def _cylinder_hits(cy: Cylinders, k: np.ndarray, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Side-wall entry range and |cos| incidence on vertical cylinders k."""
    rx, ry = o[0] - cy.center[k, 0], o[1] - cy.center[k, 1]
    a = np.maximum(d[:, 0] ** 2 + d[:, 1] ** 2, _TINY)
    half_b = rx * d[:, 0] + ry * d[:, 1]
    disc = half_b ** 2 - a * (rx ** 2 + ry ** 2 - cy.radius[k] ** 2)
    t = (-half_b - np.sqrt(np.maximum(disc, 0))) / a
    z = o[2] + t * d[:, 2]
    ok = (disc > 0) & (t > 0) & (z >= cy.z[k, 0]) & (z <= cy.z[k, 1])
    cos = np.abs((rx + t * d[:, 0]) * d[:, 0] + (ry + t * d[:, 1]) * d[:, 1]) / cy.radius[k]
    return np.where(ok, t, np.inf), np.minimum(cos, 1.0)


def _ellipsoid_hits(e: Ellipsoids, k: np.ndarray, o: np.ndarray, d: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Hit range and |cos| on ellipsoids k: solid ones at entry, foliage after an Exp(extinction) depth."""
    c, s = np.cos(e.yaw[k]), np.sin(e.yaw[k])
    rel = o[None, :] - e.center[k]
    q = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1) / e.axes[k]
    w = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], 1) / e.axes[k]
    a = (w * w).sum(1)
    half_b = (q * w).sum(1)
    disc = half_b ** 2 - a * ((q * q).sum(1) - 1.0)
    root = np.sqrt(np.maximum(disc, 0))
    t_in = np.maximum((-half_b - root) / a, 0.0)
    t_out = (-half_b + root) / a
    ext = e.extinction[k]
    depth = np.where(np.isinf(ext), 0.0, -np.log1p(-rng.random(len(k))) / ext)
    t = t_in + depth
    ok = (disc > 0) & (t < t_out)
    normal = (q + t_in[:, None] * w) / e.axes[k]  # gradient of |q|^2 at the entry point
    cos_solid = np.abs((normal * w * e.axes[k]).sum(1)) / np.maximum(np.linalg.norm(normal, axis=1), _TINY)
    return np.where(ok, t, np.inf), np.where(np.isinf(ext), np.minimum(cos_solid, 1.0), _FOLIAGE_COS)


class RayCaster:
    """Casts scans against one Scene; the bounding table of its primitives is built once."""

    def __init__(self, scene: Scene):
        self.scene = scene
        b, cy, e = scene.boxes, scene.cylinders, scene.ellipsoids
        self._xy = np.concatenate([b.center, cy.center, e.center[:, :2]])
        self._radius = np.concatenate([np.hypot(b.half[:, 0], b.half[:, 1]), cy.radius, e.axes[:, :2].max(1)])
        self._zlo = np.concatenate([b.z[:, 0], cy.z[:, 0], e.center[:, 2] - e.axes[:, 2]])
        self._zhi = np.concatenate([b.z[:, 1], cy.z[:, 1], e.center[:, 2] + e.axes[:, 2]])
        self._family = np.repeat([0, 1, 2], [len(b.yaw), len(cy.radius), len(e.yaw)])
        self._index = np.concatenate([np.arange(len(b.yaw)), np.arange(len(cy.radius)), np.arange(len(e.yaw))])

    def _pairs(self, origin: np.ndarray, dirs: np.ndarray, reach: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(ray, primitive) index pairs whose bounding cylinder the ray may cross before its reach."""
        rel = self._xy - origin[:2]
        dist = np.hypot(rel[:, 0], rel[:, 1])
        cand = np.flatnonzero(dist - self._radius < reach.max(initial=0.0))
        if cand.size == 0:
            return np.zeros(0, np.intp), np.zeros(0, np.intp)
        phi = np.arctan2(rel[cand, 1], rel[cand, 0])
        half = np.arcsin(np.clip(self._radius[cand] / np.maximum(dist[cand], _TINY), 0, 1))
        full = dist[cand] <= self._radius[cand]
        lo = np.where(full, -np.pi, phi - half)
        hi = np.where(full, np.pi, phi + half)
        # Intervals that cross +-pi are split in two.
        under, over = lo < -np.pi, hi > np.pi
        prim = np.concatenate([cand, cand[under], cand[over]])
        lo_all = np.concatenate([np.where(under, lo + 2 * np.pi, lo), np.full(under.sum(), -np.pi),
                                 np.full(over.sum(), -np.pi)])
        hi_all = np.concatenate([np.where(under, np.pi, np.where(over, np.pi, hi)), hi[under],
                                 hi[over] - 2 * np.pi])
        az = np.arctan2(dirs[:, 1], dirs[:, 0])
        order = np.argsort(az, kind='stable')
        az_sorted = az[order]
        start = np.searchsorted(az_sorted, lo_all, 'left')
        count = np.searchsorted(az_sorted, hi_all, 'right') - start
        total = int(count.sum())
        first = np.cumsum(count) - count
        pos = np.repeat(start - first, count) + np.arange(total)
        ray, prim = order[pos], np.repeat(prim, count)
        # Cull by reach and height: the ray's z over the circle's horizontal extent must meet [zlo, zhi].
        dxy = np.hypot(dirs[ray, 0], dirs[ray, 1])
        h_near = np.maximum(dist[prim] - self._radius[prim], 0.0)
        h_far = np.minimum(dist[prim] + self._radius[prim], reach[ray])
        slope = dirs[ray, 2] / np.maximum(dxy, _TINY)
        z_a, z_b = origin[2] + slope * h_near, origin[2] + slope * h_far
        keep = (h_near < h_far) & (np.maximum(z_a, z_b) >= self._zlo[prim]) & \
               (np.minimum(z_a, z_b) <= self._zhi[prim])
        keep |= dxy < 1e-6  # a vertical ray is only paired with circles around it; keep those as they are
        return ray[keep], prim[keep]

    def object_hits(self, origin: np.ndarray, dirs: np.ndarray, t: np.ndarray, max_range: float,
                    rng: np.random.Generator) -> tuple[np.ndarray, ...]:
        """Hits on this caster's primitives nearer than t (R,) (the ground hit, or inf): ray index, range,
        reflectance and |cos| per hit, several per ray possible (the caller keeps the nearest)."""
        reach = np.minimum(t, max_range) * np.hypot(dirs[:, 0], dirs[:, 1])
        ray, prim = self._pairs(origin, dirs, reach)
        out: list[list[np.ndarray]] = [[], [], [], []]
        families = ((self.scene.boxes, _box_hits), (self.scene.cylinders, _cylinder_hits),
                    (self.scene.ellipsoids, functools.partial(_ellipsoid_hits, rng=rng)))
        for fam, (store, intersect) in enumerate(families):
            sel = self._family[prim] == fam
            if not sel.any():
                continue
            r, k = ray[sel], self._index[prim[sel]]
            th, ch = intersect(store, k, origin, dirs[r])
            ok = th < np.minimum(t[r], max_range)
            for part, value in zip(out, (r[ok], th[ok], store.reflectance[k[ok]], ch[ok])):
                part.append(value)
        if not out[0]:
            return np.zeros(0, np.intp), np.zeros(0), np.zeros(0), np.zeros(0)
        return tuple(np.concatenate(part) for part in out)

    def cast(self, origin: np.ndarray, dirs: np.ndarray, max_range: float, rng: np.random.Generator,
             extra: RayCaster | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rays from world origin (3,) along unit world dirs (R, 3); `extra` casts a second, usually small,
        set of primitives with the same ground (the objects that move or come and go at this instant).

        Returns range (R,) m (inf: nothing within max_range, or water), reflectance (R,) and |cos| of the
        incidence angle (R,).
        """
        ground = self.scene.ground
        t = trace_ground(ground, origin, dirs, max_range)
        hit = origin[:2] + np.where(np.isfinite(t), t, 0.0)[:, None] * dirs[:, :2]
        _, gx, gy, _ = ground.surface(hit[:, 0], hit[:, 1])
        cos = np.abs(dirs[:, 2] - gx * dirs[:, 0] - gy * dirs[:, 1]) / np.sqrt(gx ** 2 + gy ** 2 + 1)
        refl = ground.reflectance_at(hit[:, 0], hit[:, 1])
        refl = np.where(refl > 0, refl, -1.0)  # water: the ray stops there but returns nothing
        parts = [c.object_hits(origin, dirs, t, max_range, rng) for c in (self, extra) if c is not None]
        hr, ht, h_refl, h_cos = (np.concatenate(p) for p in zip(*parts))
        if len(hr):
            order = np.lexsort((ht, hr))  # by ray, nearest first
            first = np.ones(len(order), bool)
            first[1:] = hr[order][1:] != hr[order][:-1]
            win = order[first]
            rays = hr[win]
            t[rays], refl[rays], cos[rays] = ht[win], h_refl[win], h_cos[win]
        t = np.where((refl < 0) | (t > max_range), np.inf, t)
        return t, np.maximum(refl, 0.0), cos
