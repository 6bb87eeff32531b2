"""Long-term memory (LTM) of hard triplets, one unit per environment (paper Sec. IV-C.1, Algorithm 1 line 13).

Hard triplets (anchor, positive, hardest negative) mined in the STM (`memory.hardness.forgetting_step`) enter
the unit of the anchor's environment; a unit is created the first time its environment appears and holds at
most `unit_capacity` triplets. After training on an environment, `consolidate` re-embeds every stored image
with the current network, re-scores each triplet and downsamples to a global budget balanced across units.

Storage is one compact set of arrays over all units: triplet t (of len(self)) has its three frames at
[t, 0] (anchor), [t, 1] (positive), [t, 2] (negative); its unit is the anchor's environment env[t, 0].
Arrays grow (doubling) as units fill, so no capacity is reserved for environments that never come.
"""
from __future__ import annotations

import numpy as np

from memory.short_term import EmbedFn, Frames, embed_in_chunks, read_only

ANCHOR, POSITIVE, NEGATIVE = 0, 1, 2  # position of each frame within a triplet


def budget_keep(unit: np.ndarray, hardness: np.ndarray, n_units: int, budget: int) -> np.ndarray:
    """Sorted indices (<= budget,) of the triplets kept by a budgeted consolidation pass.

    unit (T,) unit id of each triplet, hardness (T,). Each of the `n_units` units first keeps its
    floor(budget / n_units) hardest triplets; slots left unused by smaller units go to the hardest of the
    remaining triplets, whatever their unit. Ties keep the lower index.
    """
    t = len(hardness)
    if budget < 0:
        raise ValueError(f"budget_keep: budget must be >= 0, got {budget}")
    if budget >= t:
        return np.arange(t)
    quota = budget // max(n_units, 1)
    order = np.lexsort((np.arange(t), -hardness, unit))  # by unit, then hardest first, then index
    sorted_unit = unit[order]
    group_start = np.flatnonzero(np.r_[True, sorted_unit[1:] != sorted_unit[:-1]])
    rank_in_unit = np.arange(t) - np.repeat(group_start, np.diff(np.r_[group_start, t]))
    keep = np.zeros(t, dtype=bool)
    keep[order[rank_in_unit < quota]] = True
    rest = np.flatnonzero(~keep)
    rest = rest[np.argsort(-hardness[rest], kind="stable")]
    keep[rest[:budget - int(keep.sum())]] = True
    return np.flatnonzero(keep)


class LongTermMemory:
    """Per-environment units of up to `unit_capacity` hard triplets (images uint8 + positions, times, env,
    cached descriptors and a hardness score). `rng` is the default generator of `sample`; it is owned by the
    caller and not part of `state_dict`."""

    def __init__(self, unit_capacity: int, image_shape: tuple[int, int], desc_dim: int,
                 rng: np.random.Generator) -> None:
        if unit_capacity < 1:
            raise ValueError(f"LongTermMemory: unit_capacity must be >= 1, got {unit_capacity}")
        if len(image_shape) != 2 or min(image_shape) < 1:
            raise ValueError(f"LongTermMemory: image_shape must be (H, W) with H, W >= 1, got {image_shape}")
        if desc_dim < 1:
            raise ValueError(f"LongTermMemory: desc_dim must be >= 1, got {desc_dim}")
        self.unit_capacity = unit_capacity
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.desc_dim = desc_dim
        self._rng = rng
        self.units = np.zeros(0, dtype=np.int64)  # environment ids with a unit, ascending
        self._n = 0
        self._allocate(0)

    def __len__(self) -> int:
        """Number of stored triplets."""
        return self._n

    @property
    def n_units(self) -> int:
        return len(self.units)

    @property
    def images(self) -> np.ndarray:
        """Read-only view uint8 (T, 3, H, W): anchor, positive, negative images."""
        return read_only(self._images[:self._n])

    @property
    def positions(self) -> np.ndarray:
        """Read-only view float64 (T, 3, 3) m, each in its own environment's frame."""
        return read_only(self._positions[:self._n])

    @property
    def times(self) -> np.ndarray:
        """Read-only view float64 (T, 3) s."""
        return read_only(self._times[:self._n])

    @property
    def env(self) -> np.ndarray:
        """Read-only view int64 (T, 3); env[:, 0] is each triplet's unit."""
        return read_only(self._env[:self._n])

    @property
    def desc(self) -> np.ndarray:
        """Read-only view float32 (T, 3, D) of the cached descriptors."""
        return read_only(self._desc[:self._n])

    @property
    def hardness(self) -> np.ndarray:
        """Read-only view float64 (T,): score at insertion (PCA space), or after the last consolidation."""
        return read_only(self._hardness[:self._n])

    def unit_sizes(self) -> tuple[np.ndarray, np.ndarray]:
        """(units (U,), triplets per unit (U,)), units in ascending environment id."""
        unit_of = np.searchsorted(self.units, self._env[:self._n, ANCHOR])  # index into self.units
        return self.units.copy(), np.bincount(unit_of, minlength=self.n_units).astype(np.int64)

    def items(self) -> tuple[Frames, np.ndarray]:
        """All stored frames as one flat pool of 3T items for `memory.mining`, plus partner int64 (3T,).

        Item 3t + r is frame r of triplet t (r: ANCHOR, POSITIVE, NEGATIVE). Anchor and positive are each
        other's partner; a negative has none (-1). The Frames are read-only views, not copies.
        """
        n, (h, w) = self._n, self.image_shape
        frames = Frames(read_only(self._images[:n].reshape(3 * n, h, w)),
                        read_only(self._positions[:n].reshape(3 * n, 3)),
                        read_only(self._times[:n].reshape(3 * n)), read_only(self._env[:n].reshape(3 * n)),
                        read_only(self._desc[:n].reshape(3 * n, self.desc_dim)))
        partner = np.full(3 * n, -1, dtype=np.int64)
        partner[ANCHOR::3] = 3 * np.arange(n) + POSITIVE
        partner[POSITIVE::3] = 3 * np.arange(n) + ANCHOR
        return frames, partner

    def add(self, anchor: Frames, positive: Frames, negative: Frames, hardness: np.ndarray) -> None:
        """Insert T triplets, each into the unit of its anchor's environment (created on first use).

        A unit with free slots takes the triplet; a full unit keeps its `unit_capacity` hardest triplets among
        stored and new ones. That is what inserting one triplet at a time gives when a new triplet replaces
        the unit's least hard one only if it is strictly harder (ties keep the stored triplet).
        """
        hardness = np.asarray(hardness, dtype=np.float64)
        t = len(hardness)
        for name, fr in (("anchor", anchor), ("positive", positive), ("negative", negative)):
            self._check_frames(fr, t, name)
        if not np.all(np.isfinite(hardness)):
            raise ValueError("LongTermMemory.add: hardness must be finite")
        for unit in np.unique(anchor.env):
            new = np.flatnonzero(anchor.env == unit)
            stored = np.flatnonzero(self._env[:self._n, ANCHOR] == unit)
            self.units = np.union1d(self.units, [unit]).astype(np.int64)
            scores = np.concatenate([self._hardness[stored], hardness[new]])
            keep = np.zeros(len(scores), dtype=bool)
            keep[np.argsort(-scores, kind="stable")[:self.unit_capacity]] = True  # stored first on ties
            kept_new = new[keep[len(stored):]]
            evicted = stored[~keep[:len(stored)]]
            growth = len(kept_new) - len(evicted)  # >= 0 because a unit never holds more than capacity
            self._reserve(self._n + growth)
            slots = np.concatenate([evicted, np.arange(self._n, self._n + growth)])
            for r, fr in ((ANCHOR, anchor), (POSITIVE, positive), (NEGATIVE, negative)):
                self._images[slots, r] = fr.images[kept_new]
                self._positions[slots, r] = fr.positions[kept_new]
                self._times[slots, r] = fr.times[kept_new]
                self._env[slots, r] = fr.env[kept_new]
                self._desc[slots, r] = fr.desc[kept_new]
            self._hardness[slots] = hardness[kept_new]
            self._n += growth

    def consolidate(self, embed_fn: EmbedFn, margin: float, budget: int, chunk_size: int = 256) -> None:
        """Budgeted consolidation after an environment (Sec. IV-C.1).

        Re-embeds all 3T stored images with the current network, re-scores every triplet as
        h = margin + |z_a - z_p|^2 - |z_a - z_n|^2 (squared L2 on the full descriptors), then keeps at most
        `budget` triplets in total (`budget_keep`: floor(budget / n_units) hardest per unit, unused slots to
        the hardest of the rest). Kept triplets keep their relative order.
        """
        n, (h, w) = self._n, self.image_shape
        desc = embed_in_chunks(embed_fn, self._images[:n].reshape(3 * n, h, w), self.desc_dim, chunk_size)
        desc = desc.reshape(n, 3, self.desc_dim)
        self._desc[:n] = desc
        d_ap = ((desc[:, ANCHOR] - desc[:, POSITIVE]) ** 2).sum(axis=1, dtype=np.float64)
        d_an = ((desc[:, ANCHOR] - desc[:, NEGATIVE]) ** 2).sum(axis=1, dtype=np.float64)
        self._hardness[:n] = margin + d_ap - d_an
        kept = budget_keep(self._env[:n, ANCHOR], self._hardness[:n], self.n_units, budget)
        for arr in self._arrays():
            arr[:len(kept)] = arr[kept]  # fancy indexing copies first, so the overlap is safe
        self._n = len(kept)

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """min(n, len) distinct triplet indices int64, uniformly at random; `rng` defaults to the memory's."""
        rng = self._rng if rng is None else rng
        return rng.choice(self._n, size=min(n, self._n), replace=False).astype(np.int64)

    def state_dict(self) -> dict:
        """Copies of the live arrays, the unit ids and the capacity (the rng is the caller's to save)."""
        n = self._n
        return {"unit_capacity": self.unit_capacity, "units": self.units.copy(),
                "images": self._images[:n].copy(), "positions": self._positions[:n].copy(),
                "times": self._times[:n].copy(), "env": self._env[:n].copy(), "desc": self._desc[:n].copy(),
                "hardness": self._hardness[:n].copy()}

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict` from a memory with the same unit capacity, image shape and desc_dim."""
        if state["unit_capacity"] != self.unit_capacity:
            raise ValueError(f"LongTermMemory.load_state_dict: unit_capacity {state['unit_capacity']} "
                             f"!= {self.unit_capacity}")
        n = len(state["hardness"])
        expected = {"images": (n, 3, *self.image_shape), "positions": (n, 3, 3), "times": (n, 3),
                    "env": (n, 3), "desc": (n, 3, self.desc_dim), "hardness": (n,)}
        for key, shape in expected.items():
            if np.shape(state[key]) != shape:
                raise ValueError(f"LongTermMemory.load_state_dict: {key} has shape {np.shape(state[key])}, "
                                 f"expected {shape}")
        self._allocate(n)
        for arr, key in zip(self._arrays(), ("images", "positions", "times", "env", "desc", "hardness")):
            arr[:n] = state[key]
        self._n = n
        self.units = np.asarray(state["units"], dtype=np.int64).copy()

    def _arrays(self) -> tuple[np.ndarray, ...]:
        return self._images, self._positions, self._times, self._env, self._desc, self._hardness

    def _allocate(self, capacity: int) -> None:
        self._images = np.zeros((capacity, 3, *self.image_shape), dtype=np.uint8)
        self._positions = np.zeros((capacity, 3, 3), dtype=np.float64)
        self._times = np.zeros((capacity, 3), dtype=np.float64)
        self._env = np.zeros((capacity, 3), dtype=np.int64)
        self._desc = np.zeros((capacity, 3, self.desc_dim), dtype=np.float32)
        self._hardness = np.zeros(capacity, dtype=np.float64)

    def _reserve(self, size: int) -> None:
        """Grow the arrays (at least doubling) so that `size` triplets fit; live triplets are copied over."""
        if size <= len(self._hardness):
            return
        old, n = self._arrays(), self._n
        self._allocate(max(size, 2 * len(self._hardness)))
        for new, arr in zip(self._arrays(), old):
            new[:n] = arr[:n]

    def _check_frames(self, fr: Frames, t: int, name: str) -> None:
        expected = {"images": (t, *self.image_shape), "positions": (t, 3), "times": (t,), "env": (t,),
                    "desc": (t, self.desc_dim)}
        for key, shape in expected.items():
            if np.shape(getattr(fr, key)) != shape:
                raise ValueError(f"LongTermMemory.add: {name}.{key} has shape {np.shape(getattr(fr, key))}, "
                                 f"expected {shape} for {t} triplets")
        if fr.images.dtype != np.uint8:
            raise ValueError(f"LongTermMemory.add: {name}.images must be uint8, got {fr.images.dtype}")
