"""Triplet batches mined from a pool of memory items, the unit every method's optimiser step trains on.

`mine_triplets` picks a positive (Eq. 14-16) and K hardest negatives (Sec. IV-C.2) for some anchors of a
pool (`memory.mining`) and gathers every image the batch needs once; `merge_batches` joins the parts of a
mixed batch (current pairs + replay, STM + LTM anchors) into one.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from memory.items import Items
from memory.mining import LoopGate, mine_negatives, select_positives


@dataclass
class TripletBatch:
    items: Items           # (U rows) every item the batch needs, once
    anchor: np.ndarray     # (B,) row of items
    positive: np.ndarray   # (B,)
    negatives: np.ndarray  # (B, K); padding points at the anchor
    valid: np.ndarray      # (B, K) bool, False for padding where fewer than K distinct negatives exist
    source: np.ndarray     # (B,) str tag per triplet ('current', 'stm', 'ltm'), for logs and tests
    branch: np.ndarray     # (B,) int8 rule of Eq. 16 that chose each positive (memory.mining.BRANCH_*)

    @property
    def images(self) -> np.ndarray:
        """(U, H, W) uint8."""
        return self.items.images

    def __len__(self) -> int:
        return len(self.anchor)


def mine_triplets(pool: Items, anchors: np.ndarray, tau_pos_m: float, tau_neg_m: float, k: int,
                  gamma_s: float, loop_aware: bool, source: str, loop_gate: LoopGate | None = None
                  ) -> TripletBatch | None:
    """Mine (positive, K negatives) for pool rows `anchors`; anchors without a positive are dropped.
    loop_gate: which anchor-pool pairs are verified loops (memory.mining.LoopGate; asked once, its answer used
    by select_positives and mine_negatives; None: loops by position, the protocol's ground truth)."""
    anchors = np.asarray(anchors, dtype=np.int64)
    if len(anchors) == 0:
        return None
    loops = None if loop_gate is None else loop_gate(pool.frame_id[anchors], pool.frame_id)  # (B, n) bool
    pos, branch = select_positives(anchors, pool, tau_pos_m, gamma_s, loop_aware=loop_aware, loops=loops)
    keep = pos >= 0
    anchors, pos, branch = anchors[keep], pos[keep], branch[keep]
    if len(anchors) == 0:
        return None
    neg, valid = mine_negatives(anchors, pos, pool, tau_neg_m, k, None if loops is None else loops[keep])
    neg = np.where(valid, neg, anchors[:, None])  # padding points at the anchor; the loss masks it out
    used, inverse = np.unique(np.concatenate([anchors, pos, neg.ravel()]), return_inverse=True)
    b = len(anchors)
    return TripletBatch(items=pool.take(used), anchor=inverse[:b], positive=inverse[b:2 * b],
                        negatives=inverse[2 * b:].reshape(b, k), valid=valid,
                        source=np.full(b, source, dtype=object), branch=branch)


def merge_batches(batches: list[TripletBatch | None]) -> TripletBatch | None:
    batches = [b for b in batches if b is not None]
    if not batches:
        return None
    offsets = np.cumsum([0] + [len(b.items) for b in batches[:-1]])
    return TripletBatch(items=Items.concat([b.items for b in batches], copy=True),
                        anchor=np.concatenate([b.anchor + o for b, o in zip(batches, offsets)]),
                        positive=np.concatenate([b.positive + o for b, o in zip(batches, offsets)]),
                        negatives=np.concatenate([b.negatives + o for b, o in zip(batches, offsets)]),
                        valid=np.concatenate([b.valid for b in batches]),
                        source=np.concatenate([b.source for b in batches]),
                        branch=np.concatenate([b.branch for b in batches]))
