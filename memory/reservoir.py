"""Reservoir sampling (Vitter's Algorithm R), the STM's fast-consolidation rule (paper Sec. IV-B.1).

The paper writes the rule as "draw j ~ U(0, n); if j <= k, replace pair j". Read literally (j in {0..n},
replace when j <= k) that keeps k+1 of every n+1 offers and indexes one slot past the end. The unbiased
Algorithm R it cites is: the first k offers are stored; offer n (1-based, n > k) draws j uniformly from
{0, ..., n-1} and replaces slot j when j < k. Every one of the n offers is then in the reservoir with
probability exactly k/n, which `tests/test_memory_stm.py` checks with a chi-square test.
"""
from __future__ import annotations

import numpy as np


def reservoir_slot(n_offered: int, capacity: int, rng: np.random.Generator) -> int | None:
    """Slot for the `n_offered`-th offer (1-based, counting this one) into a reservoir of `capacity` slots.

    Returns n_offered - 1 while the reservoir is filling (n_offered <= capacity), otherwise a uniformly drawn
    slot j in [0, capacity) with probability capacity / n_offered, or None (the offer is dropped).
    Draws from `rng` only after the reservoir is full, one integer per offer: O(1) per offer.
    """
    if capacity < 1:
        raise ValueError(f"reservoir_slot: capacity must be >= 1, got {capacity}")
    if n_offered < 1:
        raise ValueError(f"reservoir_slot: n_offered is 1-based and must be >= 1, got {n_offered}")
    if n_offered <= capacity:
        return n_offered - 1
    j = int(rng.integers(n_offered))  # U{0, ..., n_offered - 1}
    return j if j < capacity else None
