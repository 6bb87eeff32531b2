"""er: Experience Replay (Chaudhry et al. 2019, paper [29], Sec. V-C) with a reservoir memory of pairs.

Memory: the base short-term memory, a reservoir of (query, positive) pairs over the whole stream
(Sec. IV-B1, Vitter's Algorithm R); unlike finetune it is never cleared, so it spans every environment seen.

Batch of one optimiser step (B = ocl.batch_size, r = methods.er.replay_ratio):
- n_replay = round(r * B) replay anchors drawn uniformly from the memory's items, positive = the stored
  partner (source 'stm');
- n_current = B - n_replay current anchors: the newer frame of each of the newest pairs of the stream
  (Method.recent, the "current batch"), positive = its partner (source 'current').
r = 0.5 is the usual 1:1 of ER (mammoth `models/er.py`: minibatch = batch). Right after an environment
boundary fewer than n_current new pairs exist; the batch then holds what exists (the replay count stays
n_replay, the batch is not topped up from memory). Negatives of both parts are the memory.negatives hardest
ones of the union pool current pairs + memory (the paper mines negatives for every method), and one lazy
triplet loss (Eq. 17) is taken over the whole batch.
"""
from __future__ import annotations

from memory.batches import TripletBatch, merge_batches
from memory.items import Items
from methods.base import Method


class ER(Method):
    name = 'er'

    def make_batch(self) -> TripletBatch | None:
        n_replay = round(self.hp['replay_ratio'] * self.ocl['batch_size'])
        return self.mixed_batch(self.ocl['batch_size'] - n_replay, n_replay)

    def mixed_batch(self, n_current: int, n_replay: int) -> TripletBatch | None:
        """Up to n_current newest stream pairs and n_replay memory anchors, negatives mined in their union."""
        current, memory = self.recent.items(), self.stm_items()
        pools = [p for p in (current, memory) if p is not None]
        if not pools:
            return None
        pool = Items.concat(pools)  # the newest pairs are often in the STM too: mining knows them by frame id
        parts = []
        if current is not None:
            parts.append(self.mine(pool, self.recent.newest_anchors(n_current), 'current'))
        if memory is not None:
            offset = 0 if current is None else len(current)
            n = min(n_replay, len(memory))
            parts.append(self.mine(pool, offset + self.rng.choice(len(memory), size=n, replace=False), 'stm'))
        return merge_batches(parts)
