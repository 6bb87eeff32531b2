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

Pair formation (`PairFormer`) is causal: a new frame pairs with an earlier frame of the same environment,
never with a future one.
"""
from __future__ import annotations

from collections import deque
from typing import Callable, NamedTuple

import numpy as np

from memory.reservoir import reservoir_slot

# embed_fn(images uint8 (n, H, W)) -> descriptors float32 (n, D), computed with the current network.
EmbedFn = Callable[[np.ndarray], np.ndarray]


class Frame(NamedTuple):
    """One BEV frame: image uint8 (H, W), position float64 (3,) m in its environment's frame,
    time float s, environment id int, descriptor float32 (D,)."""

    image: np.ndarray
    position: np.ndarray
    time: float
    env: int
    desc: np.ndarray

    @classmethod
    def from_state(cls, d: dict) -> "Frame":
        """Inverse of `_asdict()` after a checkpoint round trip (arrays may come back as CPU tensors)."""
        return cls(image=np.asarray(d["image"]), position=np.asarray(d["position"]), time=float(d["time"]),
                   env=int(d["env"]), desc=np.asarray(d["desc"]))


class Frames(NamedTuple):
    """A batch of n frames: images uint8 (n, H, W), positions float64 (n, 3) m, times float64 (n,) s,
    env int64 (n,), desc float32 (n, D)."""

    images: np.ndarray
    positions: np.ndarray
    times: np.ndarray
    env: np.ndarray
    desc: np.ndarray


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


def read_only(view: np.ndarray) -> np.ndarray:
    """`view` marked read-only, so callers cannot write into a memory's storage through it.
    (torch.from_numpy warns on such arrays; use torch.tensor, which copies.)"""
    view.flags.writeable = False
    return view


class ShortTermMemory:
    """Reservoir of k = capacity_items // 2 query-positive pairs in preallocated arrays.

    Live items are slots [0, len(self)); pair p is items (2p, 2p+1). Storage stays compact: removing pairs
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
        self._images = np.zeros((capacity_items, *self.image_shape), dtype=np.uint8)
        self._positions = np.zeros((capacity_items, 3), dtype=np.float64)
        self._times = np.zeros(capacity_items, dtype=np.float64)
        self._env = np.zeros(capacity_items, dtype=np.int64)
        self._desc = np.zeros((capacity_items, desc_dim), dtype=np.float32)
        self._n_items = 0
        self.n_offered = 0  # pairs ever offered to add_pair (the reservoir's n)

    def __len__(self) -> int:
        return self._n_items

    @property
    def n_pairs(self) -> int:
        return self._n_items // 2

    @property
    def images(self) -> np.ndarray:
        """Read-only view uint8 (len, H, W)."""
        return read_only(self._images[:self._n_items])

    @property
    def positions(self) -> np.ndarray:
        """Read-only view float64 (len, 3), metres in each item's environment frame."""
        return read_only(self._positions[:self._n_items])

    @property
    def times(self) -> np.ndarray:
        """Read-only view float64 (len,), seconds."""
        return read_only(self._times[:self._n_items])

    @property
    def env(self) -> np.ndarray:
        """Read-only view int64 (len,), environment ids."""
        return read_only(self._env[:self._n_items])

    @property
    def desc(self) -> np.ndarray:
        """Read-only view float32 (len, D) of the cached descriptors (as fresh as the last refresh)."""
        return read_only(self._desc[:self._n_items])

    @property
    def partner(self) -> np.ndarray:
        """int64 (len,): the paired item of each item, i ^ 1."""
        return np.arange(self._n_items, dtype=np.int64) ^ 1

    def frames(self, idx: np.ndarray) -> Frames:
        """Copies of the items `idx` (n,) int, e.g. to move hard triplets into the LTM before pruning."""
        idx = np.asarray(idx, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self._n_items):
            raise ValueError(f"ShortTermMemory.frames: indices must lie in [0, {self._n_items})")
        return Frames(self._images[idx], self._positions[idx], self._times[idx], self._env[idx],
                      self._desc[idx])

    def add_pair(self, query: Frame, positive: Frame) -> int | None:
        """Offer one pair; returns the pair slot it was written to, or None when the reservoir dropped it.

        O(1): at most one integer is drawn from the memory's rng, and two items are written.
        """
        self._check_frame(query, "query")
        self._check_frame(positive, "positive")
        self.n_offered += 1
        if self.n_pairs < self.capacity_pairs:
            slot = self.n_pairs  # free slot (stream start or after forgetting): no draw
            self._n_items += 2
        else:
            slot = reservoir_slot(self.n_offered, self.capacity_pairs, self._rng)
            if slot is None:
                return None
        self._write_pair(slot, query, positive)  # frames checked above, before any state changed
        return slot

    def replace_pair(self, slot: int, query: Frame, positive: Frame) -> None:
        """Overwrite stored pair `slot` in place, O(1) (other replacement policies, e.g. InCloud's balance)."""
        if not 0 <= slot < self.n_pairs:
            raise ValueError(f"ShortTermMemory.replace_pair: slot must lie in [0, {self.n_pairs}), got {slot}")
        self._check_frame(query, "query")
        self._check_frame(positive, "positive")
        self._write_pair(slot, query, positive)

    def remove_pairs(self, pair_indices: np.ndarray) -> None:
        """Forget the pairs `pair_indices` (k,) int (duplicates allowed); the rest move down in order."""
        pair_indices = np.unique(np.asarray(pair_indices, dtype=np.int64))
        if pair_indices.size and (pair_indices[0] < 0 or pair_indices[-1] >= self.n_pairs):
            raise ValueError(f"ShortTermMemory.remove_pairs: pair indices must lie in [0, {self.n_pairs})")
        kept = np.setdiff1d(np.arange(self.n_pairs), pair_indices)
        items = (2 * kept[:, None] + np.array([0, 1])).ravel()
        n = len(items)
        for arr in (self._images, self._positions, self._times, self._env, self._desc):
            arr[:n] = arr[items]  # fancy indexing copies first, so the overlap is safe
        self._n_items = n

    def refresh(self, embed_fn: EmbedFn, chunk_size: int = 256) -> None:
        """Re-embed every stored image with the current network (Eq. 13), `chunk_size` images per call."""
        n = self._n_items
        self._desc[:n] = embed_in_chunks(embed_fn, self._images[:n], self.desc_dim, chunk_size)

    def sample(self, n: int, rng: np.random.Generator | None = None) -> np.ndarray:
        """min(n, len) distinct item indices int64, uniformly at random; `rng` defaults to the memory's."""
        rng = self._rng if rng is None else rng
        return rng.choice(self._n_items, size=min(n, self._n_items), replace=False).astype(np.int64)

    def state_dict(self) -> dict:
        """Copies of the live arrays and the counters (the rng is the caller's to save)."""
        n = self._n_items
        return {"capacity_items": self.capacity_items, "n_offered": self.n_offered,
                "images": self._images[:n].copy(), "positions": self._positions[:n].copy(),
                "times": self._times[:n].copy(), "env": self._env[:n].copy(), "desc": self._desc[:n].copy()}

    def load_state_dict(self, state: dict) -> None:
        """Restore a `state_dict` taken from a memory with the same capacity, image shape and desc_dim."""
        if state["capacity_items"] != self.capacity_items:
            raise ValueError(f"ShortTermMemory.load_state_dict: capacity_items {state['capacity_items']} "
                             f"!= {self.capacity_items}")
        n = len(state["images"])
        expected = {"images": (n, *self.image_shape), "positions": (n, 3), "times": (n,), "env": (n,),
                    "desc": (n, self.desc_dim)}
        for key, shape in expected.items():
            if np.shape(state[key]) != shape:
                raise ValueError(f"ShortTermMemory.load_state_dict: {key} has shape {np.shape(state[key])}, "
                                 f"expected {shape}")
        if n % 2:
            raise ValueError(f"ShortTermMemory.load_state_dict: odd number of items {n}")
        for arr, key in ((self._images, "images"), (self._positions, "positions"), (self._times, "times"),
                         (self._env, "env"), (self._desc, "desc")):
            arr[:n] = state[key]
        self._n_items = n
        self.n_offered = int(state["n_offered"])

    def _check_frame(self, frame: Frame, name: str) -> None:
        if frame.image.dtype != np.uint8 or frame.image.shape != self.image_shape:
            raise ValueError(f"ShortTermMemory.add_pair: {name}.image must be uint8 {self.image_shape}, "
                             f"got {frame.image.dtype} {frame.image.shape}")
        if np.shape(frame.position) != (3,):
            raise ValueError(f"ShortTermMemory.add_pair: {name}.position must have shape (3,)")
        if np.shape(frame.desc) != (self.desc_dim,):
            raise ValueError(f"ShortTermMemory.add_pair: {name}.desc must have shape ({self.desc_dim},), "
                             f"got {np.shape(frame.desc)}")

    def _write_pair(self, slot: int, query: Frame, positive: Frame) -> None:
        for item, frame in ((2 * slot, query), (2 * slot + 1, positive)):
            self._images[item] = frame.image
            self._positions[item] = frame.position
            self._times[item] = frame.time
            self._env[item] = frame.env
            self._desc[item] = frame.desc


class PairFormer:
    """Forms query-positive pairs online from one causal stream of frames (Sec. IV-B.1 spatial constraint).

    It keeps the last `window_frames` frames it was given. A new frame's partner is the most recent of them
    that lies in the same environment at a distance d with tau_min_m <= d <= tau_pos_m; if none does, the
    frame gets no partner. Preferring the latest keeps the pair one short, same-traversal baseline apart
    (small viewpoint change, no drift); revisit positives are found later by loop-aware mining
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
        self._recent: deque[Frame] = deque(maxlen=window_frames)

    def push(self, frame: Frame) -> Frame | None:
        """Partner of `frame` among the earlier frames (or None), then remember `frame` for later ones."""
        if self._recent and self._recent[-1].env == frame.env and frame.time < self._recent[-1].time:
            raise ValueError(f"PairFormer.push: time {frame.time} s precedes the previous frame's "
                             f"{self._recent[-1].time} s in environment {frame.env}; "
                             "the stream must be causal")
        partner = None
        if self._recent:
            positions = np.stack([f.position for f in self._recent])  # (W, 3), oldest first
            dist = np.linalg.norm(positions - np.asarray(frame.position, dtype=np.float64), axis=1)
            same_env = np.array([f.env == frame.env for f in self._recent])
            ok = np.flatnonzero(same_env & (dist >= self.tau_min_m) & (dist <= self.tau_pos_m))
            if ok.size:
                partner = self._recent[ok[-1]]
        self._recent.append(frame)
        return partner

    def state_dict(self) -> dict:
        """The recent-frame window (frames as dicts of arrays), so a resumed stream pairs exactly as before."""
        return {"recent": [f._asdict() for f in self._recent]}

    def load_state_dict(self, state: dict) -> None:
        self._recent.clear()
        self._recent.extend(Frame.from_state(f) for f in state["recent"])
