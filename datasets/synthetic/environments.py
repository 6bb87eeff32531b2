"""The six synthetic environments, mirroring the paper's protocol (Sec. V-A, Table I), in protocol order.

| env    | stands for          | sensor     | platform, motion                     | scene                            |
|--------|---------------------|------------|--------------------------------------|----------------------------------|
| roads  | KITTI 00 / 02 / 08  | HDL-64E    | car, 8 m/s, 1.73 m                   | villages, country roads, highway |
| campus | NCLT, across a year | HDL-32E    | Segway, 1.5 m/s, pitch wobble        | large buildings, lawns, parking  |
| city   | HeLiPR KAIST 04/06  | VLP-16     | car, stop-and-go, 1.9 m              | street canyons, parked cars      |
| garden | BotanicGarden       | VLP-16     | robot, 1 m/s, 1.0 m                  | dense shrubs, riverside, lawns   |
| forest | Wild-Places Venman  | VLP-16     | handheld walk, roll/pitch/yaw jitter | dense trunks, understory, hills  |
| aerial | MARS-LVIG AMtown    | Livox Avia | UAV at ~45 m, looking down           | town and fields seen from above  |

Each environment has a train session (sequence 00) and one or two test sessions (as many as Table I), each a
different recording: parked cars re-drawn, foliage density changed (seasons), some structures added or
removed, and the route driven in another direction / lane / start. The static layout (terrain, buildings,
trees) comes from the environment's own random stream, so it is identical in every session.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from datasets.synthetic import objects
from datasets.synthetic.layout import Layout, Terrain
from datasets.synthetic.route import Leg, Motion, RouteShape, SessionPlan
from datasets.synthetic.scene import SceneBuilder
from datasets.synthetic.sensors import HDL32E, HDL64E, LIVOX_AVIA, VLP16, Sensor
from datasets.synthetic.traffic import TrafficSpec

# populate(layout, builder, static_rng, session, foliage, session_rng) adds the objects of one session.
Populate = Callable[[Layout, SceneBuilder, np.random.Generator, int, float, np.random.Generator], None]


@dataclass(frozen=True)
class EnvSpec:
    name: str
    sensor: Sensor
    shape: RouteShape
    terrain: Terrain
    motion: Motion
    sessions: tuple[SessionPlan, ...]  # [0] = train (sequence 00), then the test sequences 01, 02
    foliage: tuple[float, ...]         # crown / shrub density factor per session
    sections: tuple[str, ...]          # section types cycled along the loop
    section_m: float                   # typical section length, m
    margin_m: float                    # world extent beyond the route's bounding box, m
    populate: Populate
    traffic: TrafficSpec = TrafficSpec()  # what drives and walks by while a session runs


def _mutable(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, xy: np.ndarray,
             yaw: np.ndarray, radius: float, make: Callable[..., None], max_sessions: int = 3) -> None:
    """Structures that exist in some sessions only (construction sites, kiosks, sheds, tents).

    Presence per (structure, session) is drawn from the static stream, and every test session differs from
    the train one in at least one structure. Each structure has its own generator, so its shape is the same
    in every session where it stands.
    """
    kept = lay.claim(xy, radius, static)
    xy, yaw = xy[kept], yaw[kept]
    presence = static.random((len(xy), max_sessions)) < 0.5
    seeds = static.integers(0, 2 ** 63, len(xy))
    for s in range(1, max_sessions):
        if len(xy) and np.array_equal(presence[:, s], presence[:, 0]):
            presence[s % len(xy), s] = not presence[s % len(xy), 0]
    for k in np.flatnonzero(presence[:, session]):
        make(b, xy[k:k + 1], yaw[k:k + 1], np.random.default_rng(seeds[k]))


def _prototypes(b: SceneBuilder, static: np.random.Generator, xy: np.ndarray, yaw: np.ndarray, kinds: int,
                make: Callable[..., None]) -> None:
    """Objects built from a few designs: each position takes one of `kinds` designs, and every object of a
    design has the same shape (its own generator, seeded once per design). Campuses, parks and streets repeat
    the same building, tree and fence designs, which is what makes different places look alike (perceptual
    aliasing), the main source of confident false matches in real place recognition."""
    design = static.integers(0, kinds, len(xy))
    seeds = static.integers(0, 2 ** 63, kinds)
    for k in range(len(xy)):
        make(b, xy[k:k + 1], yaw[k:k + 1], np.random.default_rng(seeds[design[k]]))


def _cars_in_slots(lay: Layout, b: SceneBuilder, static: np.random.Generator, rng: np.random.Generator,
                   spacing_m: float, offset_m: tuple[float, float], sections: tuple[str, ...] | None,
                   occupancy: float, perpendicular: bool = False, turnover: float = 0.3) -> None:
    """Parking slots fixed by the layout; which slots hold a car, and which car, changes per session, and a
    `turnover` share of the slots changes state at a random time while the session runs (a car leaves or
    one arrives), so a place revisited within one session is not quite the same place."""
    xy, yaw = lay.along(static, spacing_m, offset_m, sections, jitter=0.0)
    kept = lay.claim(xy, 1.3 if perpendicular else 0.95, static)
    xy, yaw = xy[kept], yaw[kept] + (np.pi / 2 if perpendicular else 0.0)
    n = len(xy)
    here = rng.random(n) < occupancy
    flips = rng.random(n) < turnover
    when = rng.uniform(0.0, b.horizon_s, n)
    shift = rng.uniform(-0.4, 0.4, n)[:, None] * np.stack([np.cos(yaw), np.sin(yaw)], 1)
    yaw = yaw + rng.normal(0, 0.03, n) + np.pi * (rng.random(n) < 0.5)
    still = here & ~flips
    objects.cars(b, xy[still] + shift[still], yaw[still], rng)
    t = when[flips]  # a parked car leaves at t; an empty slot gets a car at t
    windows = np.where(here[flips, None], np.stack([np.zeros_like(t), t], 1), np.stack([t, np.full_like(t, np.inf)], 1))
    objects.cars(b, xy[flips] + shift[flips], yaw[flips], rng, windows)


def _side_streets(lay: Layout, static: np.random.Generator, spacing_m: float, half_width_m: float,
                  sections: tuple[str, ...]) -> None:
    """Keep cross streets (junctions, one or both sides) free of objects by claiming their strips first."""
    per = lay.loop.perimeter
    n = max(1, int(round(per / spacing_m)))
    s = (np.arange(n) + static.uniform(-0.3, 0.3, n)) * per / n
    side = static.choice([-1.0, 1.0, 0.0], n)  # -1 right, +1 left of the route, 0 both (a crossing)
    inside = np.isin(lay.section_of(s), sections)
    s, side = s[inside], side[inside]
    offsets = np.arange(half_width_m + 2.0, 45.0, half_width_m)
    angle = lay.loop.heading(s)
    normal = np.stack([-np.sin(angle), np.cos(angle)], 1)
    strips = [lay.loop.point(s)[:, None] + (sign * offsets)[None, :, None] * normal[:, None]
              for sign in (-1.0, 1.0)]
    use = np.stack([side <= 0, side >= 0])  # (2, n): is the right / left strip open
    pts = np.concatenate([strips[k][use[k]].reshape(-1, 2) for k in range(2)])
    lay.claim(pts, half_width_m, static)


def _subset(xy: np.ndarray, share: float, rng: np.random.Generator) -> np.ndarray:
    return xy[rng.random(len(xy)) < share]


def _roads(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, foliage: float,
           rng: np.random.Generator) -> None:
    village, country, highway = ('village',), ('country',), ('highway',)
    # Villages (KITTI 00 residential): side streets, houses set back from the road, low garden fences and
    # hedges, front-garden trees and shrubs, cars parked along the kerb.
    _side_streets(lay, static, 45.0, 4.0, village)
    xy, yaw = lay.along(static, 21.0, (14.0, 24.0), village)
    keep = lay.claim(xy, 7.0, static)
    objects.buildings(b, xy[keep], yaw[keep] + static.normal(0, 0.05, keep.sum()), static, (8, 14), (7, 11),
                      (4, 7.5))
    xy, yaw = lay.along(static, 9.0, (8.5, 9.2), village)
    keep = lay.claim(xy, 1.0, static)
    fence = static.random(len(xy)) < 0.45
    objects.walls(b, xy[keep & fence], yaw[keep & fence], static, (5, 8), (0.6, 1.3), 0.2)
    objects.bushes(b, xy[keep & ~fence], static, (0.5, 0.8), (1.2, 2.2), 3.0, foliage, (5, 7), yaw[keep & ~fence])
    xy, _ = lay.along(static, 10.0, (10.0, 12.0), village)
    objects.trees(b, xy[lay.claim(xy, 1.5, static)], static, (6, 12), (2, 3.5), (0.12, 0.3), (0.2, 0.4), 0.9,
                  foliage)
    xy = lay.scatter(static, 0.008, (10.0, 30.0), village)
    objects.bushes(b, xy[lay.claim(xy, 1.0, static)], static, (0.6, 1.6), (1.0, 2.5), 1.5, foliage)
    _cars_in_slots(lay, b, static, rng, 6.5, (5.6, 5.9), village, 0.7)
    # Roadside clutter everywhere but the highway: a near-continuous band of scrub, hedge and verge
    # vegetation, sign posts, bins and garden sheds, as in KITTI's residential streets (the road is rarely
    # open to the fields within 10 m).
    xy, yaw = lay.along(static, 3.0, (4.8, 7.5), village + country)
    keep = lay.claim(xy, 0.9, static) & (static.random(len(xy)) < 0.75)
    objects.bushes(b, xy[keep], static, (0.6, 1.2), (0.8, 2.6), 1.0, foliage, (1.5, 3.0), yaw[keep])
    xy, _ = lay.along(static, 12.0, (4.3, 4.6), village + country)
    objects.poles(b, xy[lay.claim(xy, 0.2, static)], static, (2.0, 3.0), 0.05, refl=0.7)
    xy, yaw = lay.along(static, 20.0, (5.0, 7.0), village)
    keep = lay.claim(xy, 0.8, static)
    objects.buildings(b, xy[keep], yaw[keep], static, (0.6, 1.2), (0.6, 1.0), (0.8, 1.3), roof_prob=0.0)
    # Country roads: tree rows, hedgerows, farm buildings in the fields.
    xy = _subset(lay.along(static, 9.0, (6.0, 8.0), country)[0], 0.8, static)
    objects.trees(b, xy[lay.claim(xy, 1.2, static)], static, (8, 16), (2.5, 4), (0.15, 0.4), (0.3, 0.45), 0.8,
                  foliage)
    xy, yaw = lay.along(static, 14.0, (8.5, 11.0), country)
    keep = lay.claim(xy, 2.0, static)
    objects.bushes(b, xy[keep], static, (0.8, 1.3), (1.5, 2.6), 2.0, foliage, (3, 5), yaw[keep])
    xy, yaw = lay.along(static, 55.0, (20.0, 32.0), country)
    keep = lay.claim(xy, 11.0, static)
    objects.buildings(b, xy[keep], yaw[keep], static, (14, 24), (10, 15), (5, 9), roof_prob=0.8)
    # Highway: continuous guard rails, noise barriers on one side, tall lamp posts.
    xy, yaw = lay.along(static, 4.0, (4.6, 4.6), highway, jitter=0.0)
    objects.walls(b, xy, yaw, static, (4.2, 4.2), (0.35, 0.35), 0.1, clearance_m=0.45, refl=(0.6, 0.7))
    xy, yaw = lay.along(static, 6.0, (10.0, 10.5), highway, sides=(1,), jitter=0.0)
    keep = lay.claim(xy, 0.5, static) & (static.random(len(xy)) < 0.85)
    objects.walls(b, xy[keep], yaw[keep], static, (6.3, 6.3), (3.0, 4.0), 0.3)
    xy, _ = lay.along(static, 35.0, (5.8, 6.0), highway)
    objects.poles(b, xy[lay.claim(xy, 0.3, static)], static, (8, 10))
    xy, _ = lay.along(static, 30.0, (5.6, 5.8), village + country)
    objects.poles(b, xy[lay.claim(xy, 0.3, static)], static, (5, 7), 0.1)
    # Everywhere: scattered trees, shrubs and a few buildings beyond the roadside.
    xy = lay.scatter(static, 0.004, (9.0, 90.0))
    objects.trees(b, xy[lay.claim(xy, 2.0, static)], static, (7, 18), (2, 4), (0.15, 0.4), (0.3, 0.5), 0.8, foliage)
    xy = lay.scatter(static, 0.002, (7.0, 60.0))
    objects.bushes(b, xy[lay.claim(xy, 1.2, static)], static, (0.6, 1.5), (0.8, 2.0), 2.0, foliage)
    xy = lay.scatter(static, 0.00025, (25.0, 90.0))
    xy = xy[lay.claim(xy, 9.0, static)]
    objects.buildings(b, xy, static.uniform(0, np.pi, len(xy)), static, (8, 16), (7, 12), (4, 8))
    # Session-only structures: site containers and cabins by the road.
    xy, yaw = lay.along(static, 70.0, (7.5, 9.0))
    _mutable(lay, b, static, session, xy, yaw, 3.5,
             lambda bb, p, y, r: objects.buildings(bb, p, y, r, (6, 12), (2.4, 3), (2.4, 3.0), roof_prob=0.0))


def _campus(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, foliage: float,
            rng: np.random.Generator) -> None:
    quad, halls, parking = ('quad',), ('halls',), ('parking',)
    # A planned campus repeats itself along its straight walkways: teaching halls of one design, an avenue
    # of one tree species, a second tree row on the lawns, lamps and low walls, each at an exact period that
    # divides the 600 m loop (30, 10, 10, 15 and 15 m), so the walkway looks the same every 30 m (perceptual
    # aliasing, as along NCLT's long paths between near-identical buildings). What tells places apart is
    # the corners, the parking rows and the construction sites.
    xy, yaw = lay.along(static, 30.0, (20.0, 21.0), quad + halls, jitter=0.0)
    keep = lay.claim(xy, 12.0, static)
    _prototypes(b, static, xy[keep], yaw[keep], 1, lambda bb, p, y, r: objects.buildings(
        bb, p, y, r, (20, 26), (14, 20), (8, 18), roof_prob=0.5))
    # The avenue is bare in the February train session (foliage).
    xy, _ = lay.along(static, 10.0, (3.5, 4.5), quad + halls, jitter=0.0)
    xy = xy[lay.claim(xy, 1.5, static)]
    _prototypes(b, static, xy, np.zeros(len(xy)), 1, lambda bb, p, y, r: objects.trees(
        bb, p, r, (8, 12), (2, 3.5), (0.15, 0.3), (0.3, 0.45), 1.0, foliage))
    xy, _ = lay.along(static, 10.0, (10.0, 10.5), quad + parking, jitter=0.0)
    xy = xy[lay.claim(xy, 2.0, static)]
    _prototypes(b, static, xy, np.zeros(len(xy)), 1, lambda bb, p, y, r: objects.trees(
        bb, p, r, (8, 18), (2.5, 5), (0.2, 0.45), (0.3, 0.5), 1.0, foliage))
    xy, _ = lay.along(static, 15.0, (2.5, 2.8), jitter=0.0)
    objects.poles(b, xy[lay.claim(xy, 0.3, static)], static, (4, 5), 0.08)
    xy, yaw = lay.along(static, 15.0, (3.0, 4.0), halls, jitter=0.0)
    keep = lay.claim(xy, 1.0, static)
    _prototypes(b, static, xy[keep], yaw[keep], 1, lambda bb, p, y, r: objects.walls(bb, p, y, r, (3, 8), (0.5, 1.0),
                                                                                       0.3))
    # Parking lots: two rows of perpendicular slots.
    for offset in (7.5, 13.0):
        _cars_in_slots(lay, b, static, rng, 2.7, (offset, offset), parking, 0.5, perpendicular=True)
    # Session changes: construction sites come and go, benches are moved.
    xy, yaw = lay.along(static, 80.0, (9.0, 14.0))
    _mutable(lay, b, static, session, xy, yaw, 6.0,
             lambda bb, p, y, r: objects.buildings(bb, p, y, r, (8, 16), (6, 10), (3, 9), roof_prob=0.3))
    xy, yaw = lay.along(rng, 15.0, (2.5, 3.2))
    keep = lay.claim(xy, 1.0, rng)
    objects.walls(b, xy[keep], yaw[keep], rng, (1.6, 2.0), (0.45, 0.8), 0.5)


def _city(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, foliage: float,
          rng: np.random.Generator) -> None:
    # Street canyons: near-continuous facades whose height depends on the district.
    for district, height in (('downtown', (18, 45)), ('residential', (8, 16)), ('commercial', (6, 12))):
        xy, yaw = lay.along(static, 11.0, (17.0, 18.0), (district,), jitter=0.05)
        keep = lay.claim(xy, 5.0, static)
        _prototypes(b, static, xy[keep], yaw[keep], 1, lambda bb, p, y, r, h=height: objects.buildings(
            bb, p, y, r, (11, 14), (12, 18), h, roof_prob=0.4))  # a district repeats one block design
    # Kerbside parking, street trees, lamp posts.
    _cars_in_slots(lay, b, static, rng, 6.0, (7.0, 7.2), None, 0.7)
    xy, _ = lay.along(static, 10.0, (9.0, 9.5), ('residential', 'commercial'))
    objects.trees(b, xy[lay.claim(xy, 1.0, static)], static, (5, 9), (1.5, 2.5), (0.1, 0.2), (0.35, 0.5), 1.2,
                  foliage)
    xy, _ = lay.along(static, 18.0, (8.5, 8.7))
    objects.poles(b, xy[lay.claim(xy, 0.3, static)], static, (6, 8))
    # Session changes (five months apart): construction hoardings and kiosks.
    xy, yaw = lay.along(static, 60.0, (9.6, 10.0))
    _mutable(lay, b, static, session, xy, yaw, 1.0,
             lambda bb, p, y, r: objects.walls(bb, p, y, r, (8, 16), (2.2, 2.6), 0.3))


def _garden(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, foliage: float,
            rng: np.random.Generator) -> None:
    shrubs, lawn, grove = ('shrubs',), ('lawn',), ('grove',)
    # The main avenue is 5 m wide (corridor_half_m 2.5) and the robot keeps lanes up to 2 m off its centre, so
    # revisits come at 0-4 m lateral offsets; plantings start beyond the path's edge.
    # Planted shrubs of two designs at regular spacing, and clipped hedges of one design lining every path
    # between them (every 4 m; a hedge is 4.4-7.8 m long): a garden repeats its plantings, so places along
    # one path look alike. Both stand taller than the robot's 1 m sensor (shrubs 1.5-3.0 m, hedges 2.5-3.5
    # m), so near plantings hide most of the far crowns that would tell one stretch of path from another.
    xy, yaw = lay.along(static, 3.0, (4.0, 4.4), shrubs + grove, jitter=0.05)
    keep = lay.claim(xy, 0.8, static)
    _prototypes(b, static, xy[keep], yaw[keep], 2, lambda bb, p, y, r: objects.bushes(
        bb, p, r, (0.6, 1.4), (1.5, 3.0), 2.5, foliage, yaw=y))
    xy, yaw = lay.along(static, 4.0, (3.4, 3.6), jitter=0.05)
    keep = lay.claim(xy, 0.5, static)
    _prototypes(b, static, xy[keep], yaw[keep], 1, lambda bb, p, y, r: objects.bushes(
        bb, p, r, (0.4, 0.6), (2.5, 3.5), 4.0, foliage, (5.5, 6.5), y))
    xy = lay.scatter(static, 0.01, (4.0, 30.0), shrubs)
    objects.bushes(b, xy[lay.claim(xy, 1.0, static)], static, (0.7, 2.0), (1.0, 3.0), 2.0, foliage)
    # Groves of broad crowns and conifers; specimen trees and flower beds on the lawns.
    xy = lay.scatter(static, 0.012, (3.0, 70.0), grove + shrubs)
    objects.trees(b, xy[lay.claim(xy, 2.0, static)], static, (8, 20), (2.5, 5), (0.2, 0.5), (0.25, 0.45), 0.8,
                  foliage, conifer_prob=0.3)
    xy = lay.scatter(static, 0.002, (4.0, 70.0), lawn)
    objects.trees(b, xy[lay.claim(xy, 2.5, static)], static, (8, 16), (3, 6), (0.25, 0.5), (0.2, 0.35), 0.8,
                  foliage)
    xy = lay.scatter(static, 0.01, (3.8, 25.0), lawn)
    objects.bushes(b, xy[lay.claim(xy, 0.9, static)], static, (0.4, 0.9), (0.3, 0.7), 3.0, foliage)
    # Pavilions and greenhouses, path lamps.
    xy, yaw = lay.along(static, 90.0, (9.0, 16.0), lawn + grove)
    keep = lay.claim(xy, 6.0, static)
    objects.buildings(b, xy[keep], yaw[keep], static, (6, 14), (5, 9), (3, 5), roof_prob=0.7)
    xy, _ = lay.along(static, 25.0, (3.1, 3.3))
    objects.poles(b, xy[lay.claim(xy, 0.2, static)], static, (3, 4), 0.06)
    # Session changes (same season): plants trimmed or grown, carts and benches moved, event tents.
    xy = lay.scatter(rng, 0.01, (3.8, 20.0), shrubs + lawn)
    objects.bushes(b, xy[lay.claim(xy, 0.8, rng)], rng, (0.4, 1.0), (0.5, 1.5), 2.5, foliage)
    xy, yaw = lay.along(rng, 30.0, (3.9, 4.4))
    keep = lay.claim(xy, 1.0, rng)
    objects.walls(b, xy[keep], yaw[keep], rng, (1.5, 2.5), (0.6, 1.2), 0.8)
    xy, yaw = lay.along(static, 100.0, (6.0, 10.0))
    _mutable(lay, b, static, session, xy, yaw, 3.5,
             lambda bb, p, y, r: objects.buildings(bb, p, y, r, (3, 6), (3, 6), (2.5, 3.5), roof_prob=1.0))


def _forest(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, foliage: float,
            rng: np.random.Generator) -> None:
    # Eucalypt forest: trunk density varies along the trail, crowns high and open.
    for stand, density in (('dense', 0.05), ('medium', 0.03), ('open', 0.015)):
        xy = lay.scatter(static, density, (1.2, 80.0), (stand,))
        objects.trees(b, xy[lay.claim(xy, 0.5, static)], static, (12, 28), (2, 4.5), (0.1, 0.4), (0.45, 0.7), 0.5,
                      foliage)
    # Understory: most of it stays, a share is re-drawn per session (regrowth, trampling), as are new logs.
    xy = lay.scatter(static, 0.05, (1.2, 40.0))
    keep = lay.claim(xy, 0.5, static) & (static.random(len(xy)) < 0.7)
    objects.bushes(b, xy[keep], static, (0.4, 1.3), (0.5, 2.0), 1.5, foliage)
    xy = lay.scatter(static, 0.003, (1.5, 50.0))
    objects.logs(b, xy[lay.claim(xy, 1.0, static)], static, (4, 10), (0.15, 0.35))
    xy = lay.scatter(static, 0.002, (1.5, 50.0))
    objects.rocks(b, xy[lay.claim(xy, 1.0, static)], static, (0.4, 1.2))
    xy = lay.scatter(rng, 0.015, (1.2, 40.0))
    objects.bushes(b, xy[lay.claim(xy, 0.5, rng)], rng, (0.4, 1.3), (0.5, 2.0), 1.5, foliage)
    xy = lay.scatter(rng, 0.0015, (1.5, 50.0))
    objects.logs(b, xy[lay.claim(xy, 1.0, rng)], rng, (6, 15), (0.2, 0.4))


def _aerial(lay: Layout, b: SceneBuilder, static: np.random.Generator, session: int, foliage: float,
            rng: np.random.Generator) -> None:
    town, fields, orchard = ('town',), ('fields',), ('orchard',)
    # The flight line is no road: objects may stand under it (clear_route=False).
    xy = lay.scatter(static, 0.0015, (0.0, 120.0), town)
    xy = xy[lay.claim(xy, 7.0, static, clear_route=False)]
    objects.buildings(b, xy, static.uniform(0, np.pi, len(xy)), static, (8, 16), (7, 12), (4, 12), roof_prob=0.8)
    xy = lay.scatter(static, 0.005, (0.0, 120.0), town + fields)
    objects.trees(b, xy[lay.claim(xy, 2.0, static, clear_route=False)], static, (5, 14), (2, 4), (0.15, 0.35),
                  (0.3, 0.5), 0.9, foliage)
    xy = lay.scatter(static, 0.04, (0.0, 120.0), orchard)
    objects.trees(b, xy[lay.claim(xy, 2.2, static, clear_route=False)], static, (3, 5), (1.5, 2.2), (0.1, 0.15),
                  (0.2, 0.3), 1.2, foliage)
    xy = lay.scatter(static, 0.0003, (0.0, 120.0), fields)
    xy = xy[lay.claim(xy, 15.0, static, clear_route=False)]
    objects.buildings(b, xy, static.uniform(0, np.pi, len(xy)), static, (25, 40), (7, 9), (2.5, 3.5), roof_prob=0.0)
    # Session changes: cars parked elsewhere, sheds built or taken down.
    xy = lay.scatter(rng, 0.0008, (0.0, 120.0), town)
    xy = xy[lay.claim(xy, 2.4, rng, clear_route=False)]
    objects.cars(b, xy, rng.uniform(0, 2 * np.pi, len(xy)), rng)
    xy = lay.scatter(static, 0.0002, (0.0, 100.0))
    _mutable(lay, b, static, session, xy, static.uniform(0, np.pi, len(xy)), 12.0,
             lambda bb, p, y, r: objects.buildings(bb, p, y, r, (15, 30), (10, 20), (5, 8), roof_prob=0.0))


def _zigzag(first_m: float, new_m: float, turns: int, perimeter_m: float, offsets_m: tuple[float, ...]
            ) -> tuple[Leg, ...]:
    """Legs of an exploring test session: out first_m, then `turns` U-turns, each leg going new_m beyond the
    previous leg's far end, leg k at lateral offset offsets_m[k % len] (left of its travel direction). Every
    leg after the first revisits the places of the earlier ones (opposite direction near its start, both
    directions further on) and ends on new ground, so the revisits of one sequence fall into separate
    segments: near each U-turn the older pass is inside the exclusion window."""
    lengths = [first_m + k * new_m for k in range(turns + 1)]
    return tuple(Leg(m / perimeter_m, 1 if k % 2 == 0 else -1, offsets_m[k % len(offsets_m)])
                 for k, m in enumerate(lengths))


def _plans(perimeter_m: float, train_m: float, offsets_m: tuple[float, ...],
           tests: tuple[tuple[float, float, float, int], ...], wander_m: float = 0.0,
           extra_height_m: float = 0.0) -> tuple[SessionPlan, ...]:
    """Train: train_m of driving at offsets_m[0], half along the loop, a U-turn and half against it (revisits
    in both directions for loop-aware mining, long enough that the largest memory fills twice). Tests:
    (start fraction, first leg m, new ground per leg m, U-turns) each, an exploring zig-zag (_zigzag) whose
    legs cycle through offsets_m, so revisits come at lateral offsets from 0 m (same side) to
    |offset_j + offset_k| (opposite directions keep opposite sides)."""
    half = train_m / 2 / perimeter_m
    lane = offsets_m[0]
    sessions = [SessionPlan(0.0, (Leg(half, 1, lane), Leg(half, -1, lane)), wander_m)]
    for k, (start, first_m, new_m, turns) in enumerate(tests):
        shifted = offsets_m[k:] + offsets_m[:k]  # the second test session starts in another lane
        sessions.append(SessionPlan(start, _zigzag(first_m, new_m, turns, perimeter_m, shifted), wander_m,
                                    (1.0 if k % 2 == 0 else -1.0) * extra_height_m))
    return tuple(sessions)


# Motion(speed m/s, speed jitter, mount height m, terrain_follow, hold_altitude, roll/pitch/yaw std deg,
#        height std m, jitter wavelength m); RouteShape(perimeter m, aspect, squareness, wobble);
# Terrain(hill std m, hill wavelength m, roughness std m, roughness wavelength m, ...).
ENV_SPECS: dict[str, EnvSpec] = {
    'roads': EnvSpec(
        'roads', HDL64E, RouteShape(1000.0, 1.6, 2.5, 0.12),
        Terrain(1.0, 150.0, 0.03, 2.0, corridor_half_m=3.6, corridor_refl=0.3, ground_refl=0.4),
        Motion(8.0, 0.2, 1.73, True, False, (0.3, 0.3, 0.3), 0.01, 20.0),
        sessions=_plans(1000.0, 2150.0, (-1.75, -1.5), ((0.3, 230.0, 100.0, 2), (0.7, 230.0, 100.0, 2))), foliage=(1.0, 0.9, 1.1),
        sections=('village', 'country', 'village', 'highway'), section_m=85.0, margin_m=60.0, populate=_roads,
        traffic=TrafficSpec(cars_per_km=8.0, car_speed_mps=(6.0, 14.0), people_per_km=2.0, people_offset_m=(-6.0, -4.5))),
    'campus': EnvSpec(
        'campus', HDL32E, RouteShape(600.0, 1.3, 10.0, 0.0),
        Terrain(1.0, 120.0, 0.02, 2.0, corridor_half_m=2.0, corridor_refl=0.35, ground_refl=0.4),
        Motion(1.5, 0.15, 1.1, True, False, (0.5, 1.5, 1.0), 0.02, 6.0),
        sessions=_plans(600.0, 2150.0, (-1.5, -1.5, -0.5, -0.5, 1.0), ((0.3, 50.0, 30.0, 4), (0.7, 50.0, 30.0, 4))), foliage=(0.35, 1.0, 0.6),  # February, September, November
        sections=('quad', 'halls', 'parking', 'halls'), section_m=75.0, margin_m=60.0, populate=_campus,
        traffic=TrafficSpec(people_per_km=120.0, people_offset_m=(-2.5, 2.5))),
    'city': EnvSpec(
        'city', VLP16, RouteShape(900.0, 1.4, 8.0, 0.02),
        Terrain(0.5, 200.0, 0.01, 2.0, corridor_half_m=5.5, corridor_refl=0.1, ground_refl=0.35),
        Motion(8.0, 0.35, 1.9, True, False, (0.3, 0.3, 0.3), 0.01, 20.0),
        sessions=_plans(900.0, 2150.0, (-1.5, -2.0), ((0.4, 230.0, 90.0, 4),)), foliage=(1.0, 0.8),
        sections=('downtown', 'residential', 'commercial', 'downtown'), section_m=85.0, margin_m=60.0,
        populate=_city, traffic=TrafficSpec(cars_per_km=16.0, car_speed_mps=(2.0, 10.0), car_offset_m=(-2.2, -1.4),
                                            people_per_km=30.0, people_offset_m=(-9.0, -8.0))),
    'garden': EnvSpec(
        'garden', VLP16, RouteShape(500.0, 1.2, 2.0, 0.25),
        Terrain(1.5, 60.0, 0.05, 3.0, corridor_half_m=2.5, corridor_refl=0.3, ground_refl=0.45,
                water=(5.0, 25.0, 0.15, 0.4)),
        Motion(1.0, 0.15, 1.0, True, False, (1.0, 1.0, 0.5), 0.02, 5.0),
        sessions=_plans(500.0, 2150.0, (-2.0, -2.0, -1.0, -1.0, 0.0), ((0.3, 45.0, 30.0, 4), (0.7, 45.0, 30.0, 4))), foliage=(1.0, 0.9, 1.05),
        sections=('shrubs', 'lawn', 'grove', 'shrubs'), section_m=60.0, margin_m=50.0, populate=_garden,
        traffic=TrafficSpec(people_per_km=60.0, people_offset_m=(-2.5, 2.5))),
    'forest': EnvSpec(
        'forest', VLP16, RouteShape(500.0, 1.1, 2.0, 0.35),
        Terrain(3.0, 80.0, 0.08, 3.0, corridor_half_m=0.9, corridor_refl=0.25, ground_refl=0.3),
        Motion(1.2, 0.35, 1.7, False, False, (6.0, 8.0, 10.0), 0.12, 3.0),
        sessions=_plans(500.0, 2150.0, (0.0, 0.8, -0.8, 1.5, -0.4), ((0.3, 45.0, 30.0, 4), (0.7, 45.0, 30.0, 4)), wander_m=0.5), foliage=(1.0, 0.75, 0.9),
        sections=('dense', 'medium', 'dense', 'open'), section_m=60.0, margin_m=50.0, populate=_forest,
        traffic=TrafficSpec(people_per_km=4.0, people_offset_m=(-1.0, 1.0))),
    'aerial': EnvSpec(
        'aerial', LIVOX_AVIA, RouteShape(1000.0, 1.5, 4.0, 0.05),
        Terrain(2.0, 150.0, 0.03, 3.0, corridor_half_m=0.0, corridor_refl=0.3, ground_refl=0.3),
        Motion(6.0, 0.1, 45.0, False, True, (1.5, 1.5, 2.0), 0.5, 30.0),
        sessions=_plans(1000.0, 2150.0, (2.0, -2.0, 0.0), ((0.4, 200.0, 90.0, 4),), extra_height_m=3.0), foliage=(1.0, 0.9),
        sections=('town', 'fields', 'town', 'orchard'), section_m=110.0, margin_m=60.0, populate=_aerial,
        traffic=TrafficSpec(cars_per_km=6.0, car_offset_m=(-40.0, 40.0))),
}
