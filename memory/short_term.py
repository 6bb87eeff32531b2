"""Short-term memory (STM) of query-positive pairs and online pair formation (paper Sec. IV-B).

The STM stores BEV frames in pairs: pair p occupies item slots 2p (query) and 2p+1 (positive), so the
partner of item i is i ^ 1 (Eq. 8's XOR). New pairs enter by reservoir sampling over pairs
(Sec. IV-B.1, `memory.reservoir`), hardness-aware forgetting removes pairs (`remove_pairs`, Sec. IV-B.2,
scores from `memory.hardness`), and `refresh` re-embeds the stored images with the current network
(Sec. IV-B.3, Eq. 13).

Reservoir counter and forgetting. `n_offered` counts every pair ever offered to `add_pair`, stored or not.
While the STM holds fewer than k = M/2 pairs (at the start, or after forgetting freed slots) a new pair is
written to the first free slot without a draw; `n_offered` still advances. Once full again, the n-th offer
replaces a uniformly drawn pair with probability k/n, as in the paper. Without forgetting every offered pair
is stored with probability exactly k/n; after forgetting, pairs arriving while slots are free are always
stored, which is the point of freeing them (room for new, harder pairs), so the sample is no longer uniform
over the stream.

Every set of frames here is a `memory.items.Items`: the STM's live items, a pair offered to it (2 rows:
query, positive), the `RecentPairs` window and the `PairFormer`'s window.

Pair formation (`PairFormer`) is causal: a new frame pairs with an earlier frame of the same environment,
never with a future one.
"""
from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np

from memory.items import Items
from memory.reservoir import reservoir_slot

# embed_fn(images uint8 (n, H, W)) -> descriptors float32 (n, D), computed with the current network.
EmbedFn = Callable[[np.ndarray], np.ndarray]


def embed_in_chunks(embed_fn: EmbedFn, images: np.ndarray, desc_dim: int, chunk_size: int) -> np.ndarray:
    """Descriptors float32 (n, desc_dim) of `images` uint8 (n, H, W), computed `chunk_size` images at a time
    so that the network never sees more than one chunk (bounded activation memory)."""
    if chunk_size < 1:
        raise ValueError(f"embed_in_chunks: chunk_size must be >= 1, got {chunk_size}")
    out = np.empty((len(images), desc_dim), dtype=np.float32)
    for start in range(0, len(images), chunk_size):
        chunk = images[start:start + chunk_size]
        desc = np.asarray(embed_fn(chunk), dtype=np.float32)
        if desc.shape != (len(chunk), desc_dim):
            raise ValueError(f"embed_fn returned shape {desc.shape}, expected {(len(chunk), desc_dim)}")
        out[start:start + len(chunk)] = desc
    return out


def pair_partners(n: int) -> np.ndarray:
    """int64 (n,): i ^ 1, the partner of each item when pairs occupy rows (2p, 2p + 1)."""
    return np.arange(n, dtype=np.int64) ^ 1


def check_items(items: Items, n: int, image_shape: tuple[int, int], desc_dim: int, where: str) -> None:
    """ValueError naming `where` unless `items` has n rows of the memory's image shape and descriptor size."""
    expected = {"images": (n, *image_shape), "positions": (n, 3), "times": (n,), "env": (n,),
                "desc": (n, desc_dim), "frame_id": (n,)}
    for key, shape in expected.items():
        if np.shape(getattr(items, key)) != shape:
            raise ValueError(f"{where}: {key} has shape {np.shape(getattr(items, key))}, expected {shape}")
    if np.asarray(items.images).dtype != np.uint8:
        raise ValueError(f"{where}: images must be uint8, got {np.asarray(items.images).dtype}")


class ShortTermMemory:
    """Reservoir of k = capacity_items // 2 query-positive pairs in preallocated `Items` storage.

    Live items are rows [0, len(self)); pair p is items (2p, 2p+1). Storage stays compact: removing pairs
    shifts the remaining ones down, keeping their order, so item indices change after `remove_pairs`.
    `rng` drives the reservoir draws; it is owned by the caller and not part of `state_dict`.
    """

    def __init__(self, capacity_items: int, image_shape: tuple[int, int], desc_dim: int,
                 rng: np.random.Generator) -> None:
        if capacity_items < 2 or capacity_items % 2:
            raise ValueError(f"ShortTermMemory: capacity_items must be even and >= 2, got {capacity_items}")
        if len(image_shape) != 2 or min(image_shape) < 1:
            raise ValueError(f"ShortTermMemory: image_shape must be (H, W) with H, W >= 1, got {image_shape}")
        if desc_dim < 1:
            raise ValueError(f"ShortTermMemory: desc_dim must be >= 1, got {desc_dim}")
        self.capacity_items = capacity_items
        self.capacity_pairs = capacity_items // 2
        self.image_shape = (int(image_shape[0]), int(image_shape[1]))
        self.desc_dim = desc_dim
        self._rng = rng
        self._store = Items.empty(capacity_items, self.image_shape, desc_dim)
        self._n_items = 0
        self.n_offered = 0  # pairs ever offered to add_pair (the reservoir's n)

    def __len__(self) -> int:
        return self._n_items

    @property
    def n_pairs(self) -> int:
        return self._n_items // 2

    @property
    def items(self) -> Items:
        """Read-only views of the live items; partner i ^ 1."""
        return self._store.view(self._n_items, pair_partners(self._n_items))

    def add_pair(self, pair: Items) -> int | None:
        """Offer one pair (2 rows: query, positive); returns the pair slot it was written to, or None when the
        reservoir dropped it. O(1): at most one integer is drawn from the memory's rng, two rows written."""
        check_items(pair, 2, self.image_shape, self.desc_dim, "ShortTermMemory.add_pair")
        self.n_offered += 1
        if self.n_pairs < self.capacity_pairs:
            slot = self.n_pairs  # free slot (stream start or after forgetting): no draw
            self._n_items += 2
        else:
            slot = reservoir_slot(self.n_offered, self.capacity_pairs, self._rng)
            if slot is None:
                return None
        self._store.put(np.array([2 * slot, 2 * slot + 1]), pair)  # checked above, before any state changed
        return slot

    def replace_pair(self, slot: int, pair: Items) -> None:
        """Overwrite stored pair `slot` in place, O(1) (other replacement policies, e.g. InCloud's balance)."""
        if not 0 <= slot < self.n_pairs:
            raise ValueError(f"ShortTermMemory.replace_pair: slot must lie in [0, {self.n_pairs}), got {slot}")
        check_items(pair, 2, self.image_shape, self.desc_dim, "ShortTermMemory.replace_pair")
        self._store.put(np.array([2 * slot, 2 * slot + 1]), pair)

    def remove_pairs(self, pair_indices: np.ndarray) -> None:
        """Forget the pairs `pair_indices` (k,) int (duplicates allowed); the rest move down in order."""
        pair_indices = np.unique(np.asarray(pair_indices, dtype=np.int64))
        if pair_indices.size and (pair_indices[0] < 0 or pair_indices[-1] >= self.n_pairs):
            raise ValueError(f"ShortTermMemory.remove_pairs: pair indices must lie in [0, {self.n_pairs})")
        kept = np.setdiff1d(np.arange(self.n_pairs), pair_indices)
        rows = (2 * kept[:, None] + np.array([0, 1])).ravel()
        self._store.put(np.arange(len(rows)), self._store.take(rows))  # take copies, so the overlap is safe
        self._n_items = len(rows)

    def refresh(self, embed_fn: EmbedFn, chunk_size: int = 256) -> None:
        """Re-embed every stored image with the current network (Eq. 13), `chunk_size` images per call."""
        n = self._n_items
        self._store.desc[:n] = embed_in_chunks(embed_fn, self._store.images[:n], self.desc_dim, chunk_size)

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """min(n, len) distinct item indices int64, uniformly at random; `rng` defaults to the memory's."""
        rng = self._rng if rng is None else rng
        return rng.choice(self._n_items, size=min(n, self._n_items), replace=False).astype(np.int64)

    def state_dict(self) -> dict:
        """Copies of the live items and the counters (the rng is the caller's to save)."""
        return {"capacity_items": self.capacity_items, "n_offered": self.n_offered,
                "items": self.items.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict` taken from a memory with the same capacity, image shape and desc_dim."""
        if state["capacity_items"] != self.capacity_items:
            raise ValueError(f"ShortTermMemory.load_state_dict: capacity_items {state['capacity_items']} "
                             f"!= {self.capacity_items}")
        items = Items.from_state(state["items"])
        n = len(items)
        if n % 2 or n > self.capacity_items:
            raise ValueError(f"ShortTermMemory.load_state_dict: {n} items, need an even number <= "
                             f"{self.capacity_items}")
        check_items(items, n, self.image_shape, self.desc_dim, "ShortTermMemory.load_state_dict")
        self._store.put(np.arange(n), items)
        self._n_items = n
        self.n_offered = int(state["n_offered"])


class RecentPairs:
    """The newest `capacity` pairs of the stream (the "current batch" of the replay methods), oldest first.

    `items` lays pair p out as rows (2p: the newer frame, 2p + 1: its partner), so rows 2p are the current
    anchors and the newest pair is last.
    """

    def __init__(self, capacity: int) -> None:
        self._pairs: deque[Items] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._pairs)

    def append(self, pair: Items) -> None:
        self._pairs.append(pair)

    def clear(self) -> None:
        self._pairs.clear()

    def newest_anchors(self, n: int) -> np.ndarray:
        """(min(n, len),) rows of `items` holding the newer frame of each of the n newest pairs."""
        return 2 * np.arange(max(0, len(self) - n), len(self))

    def items(self) -> Items | None:
        """A copy of the window as 2 * len(self) items with partners 2p <-> 2p + 1; None when empty."""
        if not self._pairs:
            return None
        items = Items.concat(list(self._pairs), copy=True)
        items.partner = pair_partners(len(items))
        return items

    def state_dict(self) -> dict:
        return {"pairs": [p.state_dict() for p in self._pairs]}

    def load_state_dict(self, state: dict) -> None:
        self._pairs.clear()
        self._pairs.extend(Items.from_state(p) for p in state["pairs"])


class PairFormer:
    """Forms query-positive pairs online from one causal stream of frames (Sec. IV-B.1 spatial constraint).

    It keeps the last `window_frames` frames it was given (1-row `Items`). A new frame's partner is the most
    recent of them that lies in the same environment at a distance d with tau_min_m <= d <= tau_pos_m; if
    none does, the frame gets no partner. Preferring the latest keeps the pair one short, same-traversal
    baseline apart (small viewpoint change, no drift); revisit positives are found later by loop-aware mining
    (`memory.mining`). tau_min_m (0.5 m) keeps near-duplicate images of a stopped vehicle out of the STM.
    The window bounds memory: at 10 Hz the default 32 frames span 3.2 s, enough to find a frame 0.5 m back
    at 0.16 m/s or faster.
    """

    def __init__(self, tau_min_m: float = 0.5, tau_pos_m: float = 5.0, window_frames: int = 32) -> None:
        if not 0.0 <= tau_min_m <= tau_pos_m:
            raise ValueError(f"PairFormer: need 0 <= tau_min_m <= tau_pos_m, got {tau_min_m}, {tau_pos_m}")
        if window_frames < 1:
            raise ValueError(f"PairFormer: window_frames must be >= 1, got {window_frames}")
        self.tau_min_m = tau_min_m
        self.tau_pos_m = tau_pos_m
        self._recent: deque[Items] = deque(maxlen=window_frames)

    def push(self, frame: Items) -> Items | None:
        """The pair (frame, partner) as 2 rows when `frame` (1 row) has a partner among the earlier frames,
        else None; then remember `frame` for later ones."""
        env, time = int(frame.env[0]), float(frame.times[0])
        if self._recent and int(self._recent[-1].env[0]) == env and time < float(self._recent[-1].times[0]):
            raise ValueError(f"PairFormer.push: time {time} s precedes the previous frame's "
                             f"{float(self._recent[-1].times[0])} s in environment {env}; "
                             "the stream must be causal")
        pair = None
        if self._recent:
            positions = np.concatenate([f.positions for f in self._recent])  # (W, 3), oldest first
            dist = np.linalg.norm(positions - frame.positions[0], axis=1)
            same_env = np.array([int(f.env[0]) == env for f in self._recent])
            ok = np.flatnonzero(same_env & (dist >= self.tau_min_m) & (dist <= self.tau_pos_m))
            if ok.size:
                pair = Items.concat([frame, self._recent[ok[-1]]], copy=True)
                pair.partner = pair_partners(2)
        self._recent.append(frame)
        return pair

    def state_dict(self) -> dict:
        """The recent-frame window, so a resumed stream pairs exactly as before."""
        return {"recent": [f.state_dict() for f in self._recent]}

    def load_state_dict(self, state: dict) -> None:
        self._recent.clear()
        self._recent.extend(Items.from_state(f) for f in state["recent"])
