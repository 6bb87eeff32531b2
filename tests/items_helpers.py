"""Small `memory.items.Items` builders for the memory, mining and method tests."""
from __future__ import annotations

import numpy as np

from memory.items import Items


def make_items(positions, *, desc=None, times=None, env=None, frame_id=None, partner=None, images=None,
               image_shape=(1, 1)) -> Items:
    """Items of len(positions) rows; positions may be x coordinates (n,) or (n, 3) m. Defaults: times and
    frame ids 0..n-1, env 0, no partners, zero images, 1-D zero descriptors."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim == 1:
        positions = np.stack([positions, np.zeros_like(positions), np.zeros_like(positions)], axis=1)
    n = len(positions)
    arange = np.arange(n)
    return Items(images=np.zeros((n, *image_shape), np.uint8) if images is None else np.asarray(images, np.uint8),
                 positions=positions,
                 times=np.asarray(arange if times is None else times, dtype=np.float64),
                 env=np.asarray(np.zeros(n) if env is None else env, dtype=np.int64),
                 desc=np.zeros((n, 1), np.float32) if desc is None else np.asarray(desc, np.float32),
                 frame_id=np.asarray(arange if frame_id is None else frame_id, dtype=np.int64),
                 partner=np.asarray(np.full(n, -1) if partner is None else partner, dtype=np.int64))


def frame(frame_id: int, x: float = 0.0, env: int = 0, time: float | None = None, dim: int = 1,
          image=None, desc=None) -> Items:
    """One 1x1 frame (1 row) whose pixel, time and descriptor identify `frame_id` unless given."""
    image = np.full((1, 1, 1), frame_id % 256, np.uint8) if image is None else np.asarray(image)[None]
    desc = np.full((1, dim), frame_id, np.float32) if desc is None else np.asarray(desc, np.float32)[None]
    return Items(images=image.astype(np.uint8), positions=np.array([[x, 0.0, 0.0]]),
                 times=np.array([float(frame_id if time is None else time)]), env=np.array([env]),
                 desc=desc, frame_id=np.array([frame_id]), partner=np.array([-1]))


def pair(query: Items, positive: Items) -> Items:
    """A pair (2 rows: query, positive), partners of each other."""
    out = Items.concat([query, positive], copy=True)
    out.partner = np.array([1, 0])
    return out
