"""joint: the usual continual-learning upper bound. It starts from the offline model every online method starts
from and, before the first evaluation, trains on every environment's training sequence at once (`fit`), then
is evaluated after every step unchanged (no online learning).

Its training step is the online methods' own (Method.train_step: lazy triplet loss, K hardest negatives,
ocl.batch_size anchors, Adam at ocl.lr), so the row differs from them only in what it may see: every
environment, in random order, for methods.joint.epochs passes, instead of one causal pass, one environment
after another. Pairs are formed as the stream forms them (memory.short_term.PairFormer); each epoch visits
every pair's two frames once as anchors, positive = the other frame; negatives are mined among the batch and
memory.size frames drawn uniformly from all environments (a memory of the online methods' size). Descriptors
for mining are refreshed every memory.refresh_every steps, as the memories refresh theirs.

Why not train_offline.py's recipe with pretrain.environments=all (the first joint row): on generator version
4 with the quick preset it reached a mean max F1 of 0.60 from random weights in 8 epochs, and from the first
model 0.66 after one epoch at lr 1e-4 (0.64 after two) or 0.68 after one at 1e-3 (0.53 after two), below
the online methods it should bound (ER: 0.74 after the last step).

A run killed during `fit` starts it again (same seed, same model); its checkpoint comes after it.
"""
from __future__ import annotations

import numpy as np
from tqdm import tqdm

from memory.items import Items
from memory.rows import RowStack
from memory.short_term import PairFormer
from methods.base import Method
from utils.config import ConfigError


class Joint(Method):
    name = 'joint'
    trains = False  # nothing is learned from the stream

    @staticmethod
    def check_config(cfg: dict) -> None:
        if cfg['pretrain']['environments'] != 'first':
            raise ConfigError('key pretrain.environments: method joint starts from the first environment\'s '
                              'offline model and trains on every environment itself (methods.joint); leave '
                              'pretrain.environments=first')

    def fit(self, sequences: list) -> None:
        """Train on every environment's training sequence (BevSequence: images (N, S, S) uint8, positions
        (N, 3) m, times (N,) s); environment k's frames get env id k."""
        n = sum(map(len, sequences))
        frames = Items(images=RowStack([np.asarray(s.images) for s in sequences]),  # no copy of the images
                       positions=np.concatenate([s.positions for s in sequences]),
                       times=np.concatenate([s.times for s in sequences]),
                       env=np.concatenate([np.full(len(s), k, dtype=np.int64) for k, s in enumerate(sequences)]),
                       desc=np.zeros((n, self.dim), dtype=np.float32), frame_id=np.arange(n, dtype=np.int64),
                       partner=np.full(n, -1, dtype=np.int64))
        pairs = self._pairs(frames)                                    # (P, 2) frame rows (query, positive)
        sides = np.concatenate([pairs, pairs[:, ::-1]])                # (2P, 2): each frame of a pair as anchor
        b, m = self.ocl['batch_size'], min(self.mem['size'], n)
        bar = tqdm(total=self.hp['epochs'] * -(-len(sides) // b), desc='joint', unit='step',
                   disable=not self.cfg['progress'])
        for _ in range(self.hp['epochs']):
            order = self.rng.permutation(len(sides))
            for s in range(0, len(order), b):
                bar.update()
                if self.steps % self.mem['refresh_every'] == 0:
                    frames.desc[:] = np.concatenate([self.embed(q.images) for q in sequences])
                anchor, positive = sides[order[s:s + b]].T
                k = len(anchor)
                pool = frames.take(np.concatenate([anchor, positive, self.rng.choice(n, size=m, replace=False)]))
                pool.partner[:2 * k] = np.concatenate([np.arange(k, 2 * k), np.arange(k)])
                batch = self.mine(pool, np.arange(k), 'stm')
                if batch is not None:
                    self.train_step(batch)
        bar.close()

    def _pairs(self, frames: Items) -> np.ndarray:
        """(P, 2) rows (query, positive) of the pairs that the stream's PairFormer forms."""
        former, pairs = PairFormer(self.mem['tau_min_m'], self.mem['tau_pos_m']), []
        for i in range(len(frames)):
            pair = former.push(frames.take([i]))
            if pair is not None:
                pairs.append(pair.frame_id)
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)
