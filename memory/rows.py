"""Several arrays read as one stack of rows, without copying them.

The replay methods mine each batch from the STM and the LTM together: one pool of 2N + 3T items. Copying
their images and descriptors into one new array at every optimiser step moved ~25 MB per step at the CPU
preset and ~290 MB at the paper preset (M = 1000: 4000 items of 201 x 201 uint8 images and 8192-D float32
descriptors, ~120 ms on the project's CPU). A RowStack keeps the parts as they are: indexing gathers only the
rows a batch uses, and `parts` lets a consumer work block by block (negative mining's distance product).
"""
from __future__ import annotations

import numpy as np


class RowStack:
    """Read-only view of arrays (n_i, ...) as one (sum n_i, ...) array; supports integer-array row indexing.

    A part that is itself a RowStack contributes its parts, so stacks of stacks stay flat.
    """

    def __init__(self, parts: list[np.ndarray | RowStack]):
        parts = [q for p in parts for q in (p.parts if isinstance(p, RowStack) else [p])]
        if not parts:
            raise ValueError("RowStack: need at least one part")
        tail, dtype = parts[0].shape[1:], parts[0].dtype
        for i, p in enumerate(parts):
            if p.ndim < 1 or p.shape[1:] != tail or p.dtype != dtype:
                raise ValueError(f"RowStack: part {i} is {p.dtype} {p.shape}, part 0 is {dtype} (n, *{tail})")
        self.parts = list(parts)
        self.starts = np.cumsum([0] + [len(p) for p in parts])  # (P + 1,) first row of each part, then n
        self.shape = (int(self.starts[-1]),) + tail
        self.dtype = dtype

    def __len__(self) -> int:
        return self.shape[0]

    def __getitem__(self, idx) -> np.ndarray:
        """Rows idx (k,) int in [0, n) as a new (k, ...) array, in the order given."""
        idx = np.asarray(idx)
        if idx.ndim != 1 or not (idx.dtype.kind in 'iu' or idx.size == 0):
            raise IndexError(f"RowStack: index with a 1-D integer array, got {idx.dtype} {idx.shape}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"RowStack: row indices must lie in [0, {len(self)}), got [{idx.min()}, {idx.max()}]")
        part = np.searchsorted(self.starts, idx, side='right') - 1  # (k,) which part holds each row
        out = np.empty((len(idx),) + self.shape[1:], dtype=self.dtype)
        for j in np.unique(part):
            rows = part == j
            out[rows] = self.parts[j][idx[rows] - self.starts[j]]
        return out
