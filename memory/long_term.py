"""Long-term memory (LTM) of hard triplets, one unit per environment (paper Sec. IV-C.1, Algorithm 1 line 13).

Hard triplets (anchor, positive, hardest negative) mined in the STM (`memory.hardness.forgetting_step`) enter
the unit of the anchor's environment; a unit is created the first time its environment appears and holds at
most `unit_capacity` triplets. After training on an environment, `consolidate` re-embeds every stored image
with the current network, re-scores each triplet and downsamples to a global budget balanced across units.

Storage is one `memory.items.Items` over all units: triplet t (of len(self)) has its three frames at rows
3t + ANCHOR, 3t + POSITIVE and 3t + NEGATIVE; anchor and positive are each other's partner, a negative has
none. Its unit is the anchor's environment. Storage grows (doubling) as units fill, so no capacity is
reserved for environments that never come. Each triplet is identified by its three frame ids.
"""
from __future__ import annotations

import numpy as np

from memory.hardness import triplet_hardness
from memory.items import Items, read_only
from memory.short_term import EmbedFn, check_items, embed_in_chunks

ANCHOR, POSITIVE, NEGATIVE = 0, 1, 2  # row of each frame within a triplet


def triplet_partners(t: int) -> np.ndarray:
    """int64 (3t,): anchor <-> positive of each triplet, -1 for negatives."""
    partner = np.full(3 * t, -1, dtype=np.int64)
    partner[ANCHOR::3] = 3 * np.arange(t) + POSITIVE
    partner[POSITIVE::3] = 3 * np.arange(t) + ANCHOR
    return partner


def triplet_rows(t: np.ndarray) -> np.ndarray:
    """Rows (3k,) of triplets t (k,), in triplet order."""
    return (3 * np.asarray(t, dtype=np.int64)[:, None] + np.arange(3)).ravel()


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
    """Per-environment units of up to `unit_capacity` hard triplets (their frames' images, positions, times,
    env, frame ids and cached descriptors, plus a hardness score). `rng` is the default generator of
    `sample`; it is owned by the caller and not part of `state_dict`."""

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
    def items(self) -> Items:
        """Read-only views of the 3T stored frames (row 3t + r is frame r of triplet t)."""
        return self._store.view(3 * self._n, triplet_partners(self._n))

    @property
    def hardness(self) -> np.ndarray:
        """Read-only view float64 (T,): score at insertion, or after the last consolidation."""
        return read_only(self._hardness[:self._n])

    @property
    def unit_of(self) -> np.ndarray:
        """int64 (T,): each triplet's unit, its anchor's environment."""
        return self._store.env[ANCHOR:3 * self._n:3].copy()

    def unit_sizes(self) -> tuple[np.ndarray, np.ndarray]:
        """(units (U,), triplets per unit (U,)), units in ascending environment id."""
        unit_index = np.searchsorted(self.units, self.unit_of)
        return self.units.copy(), np.bincount(unit_index, minlength=self.n_units).astype(np.int64)

    def contains(self, triplets: Items) -> np.ndarray:
        """bool (T,): which of the triplets (3T rows in triplet layout) are stored already (same frame ids)."""
        stored = {tuple(t) for t in self._store.frame_id[:3 * self._n].reshape(-1, 3).tolist()}
        return np.array([tuple(t) in stored for t in np.asarray(triplets.frame_id).reshape(-1, 3).tolist()],
                        dtype=bool)

    def add(self, triplets: Items, hardness: np.ndarray) -> tuple[int, int]:
        """Insert T triplets (3T rows in triplet layout), each into the unit of its anchor's environment
        (created on first use); returns (inserted, evicted) triplet counts.

        A unit with free slots takes the triplet; a full unit keeps its `unit_capacity` hardest triplets among
        stored and new ones. That is what inserting one triplet at a time gives when a new triplet replaces
        the unit's least hard one only if it is strictly harder (ties keep the stored triplet).
        """
        hardness = np.asarray(hardness, dtype=np.float64)
        t = len(hardness)
        check_items(triplets, 3 * t, self.image_shape, self.desc_dim, "LongTermMemory.add")
        if not np.all(np.isfinite(hardness)):
            raise ValueError("LongTermMemory.add: hardness must be finite")
        anchor_env = np.asarray(triplets.env)[ANCHOR::3]
        inserted = evicted_total = 0
        for unit in np.unique(anchor_env):
            new = np.flatnonzero(anchor_env == unit)
            stored = np.flatnonzero(self.unit_of == unit)
            self.units = np.union1d(self.units, [unit]).astype(np.int64)
            scores = np.concatenate([self._hardness[stored], hardness[new]])
            keep = np.zeros(len(scores), dtype=bool)
            keep[np.argsort(-scores, kind="stable")[:self.unit_capacity]] = True  # stored first on ties
            kept_new = new[keep[len(stored):]]
            evicted = stored[~keep[:len(stored)]]
            growth = len(kept_new) - len(evicted)  # >= 0 because a unit never holds more than capacity
            self._reserve(self._n + growth)
            slots = np.concatenate([evicted, np.arange(self._n, self._n + growth)])
            self._store.put(triplet_rows(slots), triplets.take(triplet_rows(kept_new)))
            self._hardness[slots] = hardness[kept_new]
            self._n += growth
            inserted += len(kept_new)
            evicted_total += len(evicted)
        return inserted, evicted_total

    def rescore(self, embed_fn: EmbedFn, margin: float, chunk_size: int = 256) -> None:
        """Re-embed all 3T stored images with the current network and re-score every triplet
        (`memory.hardness.triplet_hardness` on the full descriptors)."""
        rows = 3 * self._n
        self._store.desc[:rows] = embed_in_chunks(embed_fn, self._store.images[:rows], self.desc_dim, chunk_size)
        z = self._store.desc[:rows]
        self._hardness[:self._n] = triplet_hardness(z[ANCHOR::3], z[POSITIVE::3], z[NEGATIVE::3], margin)

    def keep(self, triplets: np.ndarray) -> None:
        """Keep only the triplets `triplets` (k,) sorted distinct indices, in their order."""
        triplets = np.asarray(triplets, dtype=np.int64)
        if triplets.size and (np.any(np.diff(triplets) <= 0) or triplets[0] < 0 or triplets[-1] >= self._n):
            raise ValueError(f"LongTermMemory.keep: need sorted distinct triplet indices in [0, {self._n})")
        k = len(triplets)
        self._store.put(np.arange(3 * k), self._store.take(triplet_rows(triplets)))  # take copies first
        self._hardness[:k] = self._hardness[triplets]
        self._n = k

    def consolidate(self, embed_fn: EmbedFn, margin: float, budget: int, chunk_size: int = 256) -> int:
        """Budgeted consolidation after an environment (Sec. IV-C.1): `rescore`, then keep at most `budget`
        triplets (`budget_keep`: floor(budget / n_units) hardest per unit, unused slots to the hardest of the
        rest), in their relative order. Returns the number of triplets dropped."""
        self.rescore(embed_fn, margin, chunk_size)
        before = self._n
        self.keep(budget_keep(self.unit_of, self._hardness[:self._n], self.n_units, budget))
        return before - self._n

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """min(n, len) distinct triplet indices int64, uniformly at random; `rng` defaults to the memory's."""
        rng = self._rng if rng is None else rng
        return rng.choice(self._n, size=min(n, self._n), replace=False).astype(np.int64)

    def state_dict(self) -> dict:
        """Copies of the live triplets, the unit ids and the capacity (the rng is the caller's to save)."""
        return {"unit_capacity": self.unit_capacity, "units": self.units.copy(),
                "items": self.items.state_dict(), "hardness": self._hardness[:self._n].copy()}

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict` from a memory with the same unit capacity, image shape and desc_dim."""
        if state["unit_capacity"] != self.unit_capacity:
            raise ValueError(f"LongTermMemory.load_state_dict: unit_capacity {state['unit_capacity']} "
                             f"!= {self.unit_capacity}")
        hardness = np.asarray(state["hardness"], dtype=np.float64)
        n = len(hardness)
        items = Items.from_state(state["items"])
        check_items(items, 3 * n, self.image_shape, self.desc_dim, "LongTermMemory.load_state_dict")
        self._allocate(n)
        self._store.put(np.arange(3 * n), items)
        self._hardness[:n] = hardness
        self._n = n
        self.units = np.asarray(state["units"], dtype=np.int64).copy()

    def _allocate(self, capacity: int) -> None:
        self._store = Items.empty(3 * capacity, self.image_shape, self.desc_dim)
        self._hardness = np.zeros(capacity, dtype=np.float64)

    def _reserve(self, size: int) -> None:
        """Grow the storage (at least doubling) so that `size` triplets fit; live triplets are copied over."""
        if size <= len(self._hardness):
            return
        old, old_hardness, n = self._store, self._hardness, self._n
        self._allocate(max(size, 2 * len(self._hardness)))
        self._store.put(np.arange(3 * n), old.take(np.arange(3 * n)))
        self._hardness[:n] = old_hardness[:n]
