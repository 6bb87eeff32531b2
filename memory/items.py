"""Memory items: the one struct-of-arrays type for every set of frames the memories hold or mine from.

The short-term memory's live slots, the long-term memory's triplets (three items each), the window of the
newest pairs, the mining pool of a replay batch and the images of a triplet batch are all `Items`. Row i is
one stored copy of a stream frame:

    images    (n, H, W) uint8     BEV image
    positions (n, 3) float64, m   in the frame's own environment's coordinate frame
    times     (n,) float64, s
    env       (n,) int64          environment id (protocol step)
    desc      (n, D) float32      cached descriptor (as fresh as the memory's last refresh)
    frame_id  (n,) int64          stable id of the stream frame (the method's running frame count)
    partner   (n,) int64          row of the paired item in the same Items, -1 when none

One frame is often stored several times: it is the query of its own pair and the positive of the next one,
and the LTM copies frames out of the STM. `frame_id` is what tells mining that two rows are one frame (so K
negatives are K distinct frames and a positive is never a copy of its anchor, `memory.mining`).

A pool built with `concat` keeps its parts' images and descriptors where they are (`memory.rows.RowStack`,
no copy: they are most of the memories' bytes); `take` gathers only the rows a batch needs.
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from memory.rows import RowStack

DATA_FIELDS = ('images', 'positions', 'times', 'env', 'desc', 'frame_id')  # everything but partner


@dataclass
class Items:
    images: np.ndarray | RowStack
    positions: np.ndarray
    times: np.ndarray
    env: np.ndarray
    desc: np.ndarray | RowStack
    frame_id: np.ndarray
    partner: np.ndarray

    def __len__(self) -> int:
        return len(self.times)

    @classmethod
    def empty(cls, n: int, image_shape: tuple[int, int], desc_dim: int) -> 'Items':
        """n zeroed rows (preallocated storage of a memory); partner -1."""
        return cls(images=np.zeros((n, *image_shape), dtype=np.uint8), positions=np.zeros((n, 3)),
                   times=np.zeros(n), env=np.zeros(n, dtype=np.int64),
                   desc=np.zeros((n, desc_dim), dtype=np.float32), frame_id=np.zeros(n, dtype=np.int64),
                   partner=np.full(n, -1, dtype=np.int64))

    @classmethod
    def of_frames(cls, frames, desc: np.ndarray, first_id: int) -> 'Items':
        """Stream frames (objects with image, position, time, env) and their descriptors (n, D) as n items
        with frame ids first_id, first_id + 1, ... and no partners."""
        n = len(frames)
        return cls(images=np.stack([f.image for f in frames]).astype(np.uint8, copy=False),
                   positions=np.stack([np.asarray(f.position, dtype=np.float64) for f in frames]),
                   times=np.array([f.time for f in frames], dtype=np.float64),
                   env=np.array([f.env for f in frames], dtype=np.int64),
                   desc=np.asarray(desc, dtype=np.float32), frame_id=first_id + np.arange(n, dtype=np.int64),
                   partner=np.full(n, -1, dtype=np.int64))

    @classmethod
    def of_sequence(cls, seq, env: int, desc: np.ndarray, first_id: int) -> 'Items':
        """A whole sequence (images (n, S, S) uint8, positions (n, 3) m, times (n,) s: datasets.cache.BevSequence)
        of environment `env` and its descriptors (n, D) as n items, frame ids from first_id, no partners. The
        images are the sequence's own array, not a copy."""
        n = len(seq)
        return cls(images=np.asarray(seq.images), positions=np.asarray(seq.positions, dtype=np.float64),
                   times=np.asarray(seq.times, dtype=np.float64), env=np.full(n, env, dtype=np.int64),
                   desc=np.asarray(desc, dtype=np.float32), frame_id=first_id + np.arange(n, dtype=np.int64),
                   partner=np.full(n, -1, dtype=np.int64))

    def view(self, n: int, partner: np.ndarray) -> 'Items':
        """Read-only views of the first n rows with the given partner array (a memory's live items)."""
        return Items(**{k: read_only(getattr(self, k)[:n]) for k in DATA_FIELDS}, partner=read_only(partner))

    def take(self, idx: np.ndarray) -> 'Items':
        """Copies of rows idx (k,), in that order. A partner that is among the taken rows points to its new
        row (one of its new rows when idx repeats it); one that is not becomes -1."""
        idx = np.asarray(idx, dtype=np.int64)
        new_row = np.full(len(self), -1, dtype=np.int64)
        new_row[idx] = np.arange(len(idx))
        old = self.partner[idx]
        partner = np.where(old >= 0, new_row[np.maximum(old, 0)], -1)
        return Items(**{k: np.asarray(getattr(self, k)[idx]) for k in DATA_FIELDS}, partner=partner)

    def put(self, rows: np.ndarray, src: 'Items') -> None:
        """Write src's rows (len(rows) of them) into rows of this storage; partners are the owner's layout."""
        for k in DATA_FIELDS:
            getattr(self, k)[rows] = getattr(src, k)

    @staticmethod
    def concat(parts: list['Items'], copy: bool = False) -> 'Items':
        """One pool of all rows, partners offset. Images and descriptors become a RowStack of the parts'
        arrays (no copy) unless copy=True; the small metadata arrays are concatenated."""
        offsets = np.cumsum([0] + [len(p) for p in parts[:-1]])
        partner = np.concatenate([np.where(p.partner >= 0, p.partner + o, -1) for p, o in zip(parts, offsets)])
        return Items(images=_join([p.images for p in parts], copy), desc=_join([p.desc for p in parts], copy),
                     **{k: np.concatenate([getattr(p, k) for p in parts])
                        for k in ('positions', 'times', 'env', 'frame_id')}, partner=partner)

    def state_dict(self) -> dict:
        return {f.name: np.array(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_state(cls, state: dict) -> 'Items':
        """Inverse of `state_dict` (after a checkpoint round trip the arrays may come back as CPU tensors)."""
        dtypes = {'images': np.uint8, 'positions': np.float64, 'times': np.float64, 'env': np.int64,
                  'desc': np.float32, 'frame_id': np.int64, 'partner': np.int64}
        return cls(**{k: np.array(np.asarray(state[k]), dtype=t) for k, t in dtypes.items()})


def _join(arrays: list, copy: bool) -> np.ndarray | RowStack:
    if not copy:
        return RowStack(arrays)
    return np.concatenate([a[np.arange(len(a))] if isinstance(a, RowStack) else a for a in arrays])


def read_only(view: np.ndarray) -> np.ndarray:
    """`view` marked read-only, so callers cannot write into a memory's storage through it.
    (torch.from_numpy warns on such arrays; use torch.tensor, which copies.)"""
    view = view.view()
    view.flags.writeable = False
    return view
