"""The online stream (Sec. V-D): each scan is seen once, in time order, and nothing after "now" is reachable.

`Stream` hands out frames one at a time; `past(i)` gives an earlier frame again (its image, position and
time were observed already, so using them is causal) and raises FutureAccessError for any frame not yet
delivered. The stream position is part of a run's checkpoint, so a resumed run continues where it stopped.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from datasets.cache import BevSequence


class FutureAccessError(RuntimeError):
    """Something asked for a frame the stream has not delivered yet."""


@dataclass
class Frame:
    index: int             # position in the stream (0-based)
    image: np.ndarray      # (S, S) uint8 BEV image
    position: np.ndarray   # (3,) float64, m
    time: float            # s
    env: int               # environment id (protocol step)


class Stream:
    def __init__(self, seq: BevSequence, env: int, start: int = 0):
        self._seq, self.env, self.next_index = seq, env, start

    def __len__(self) -> int:
        return len(self._seq)

    def __iter__(self):
        return self

    def __next__(self) -> Frame:
        if self.next_index >= len(self._seq):
            raise StopIteration
        self.next_index += 1
        return self.past(self.next_index - 1)

    def take(self, n: int) -> list[Frame]:
        """Up to n next frames (fewer at the end of the stream)."""
        return [f for _, f in zip(range(n), self)]

    def past(self, i: int) -> Frame:
        if not 0 <= i < self.next_index:
            raise FutureAccessError(f'frame {i} of {self._seq.name} requested, but only frames '
                                    f'0..{self.next_index - 1} have been streamed')
        return Frame(index=i, image=np.asarray(self._seq.images[i]), position=self._seq.positions[i].copy(),
                     time=float(self._seq.times[i]), env=self.env)
