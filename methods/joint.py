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

Not train_offline.py's recipe with pretrain.environments=all (the first joint row): on this protocol it
stayed below the online methods it should bound (REPRODUCE.md, Quick mode, has the measurements).

A run killed during `fit` resumes it from its last mid-fit checkpoint (every ocl.ckpt_every training steps:
the step, the epoch's order and the descriptors used for mining; the model, optimiser and rng are in every
checkpoint), with the numbers of an uninterrupted run.
"""
from __future__ import annotations

import math
from typing import Callable

import numpy as np
from tqdm import tqdm

from memory.items import Items
from memory.short_term import PairFormer
from methods.base import Method, numpy_tree
from utils.config import ConfigError


class Joint(Method):
    name = 'joint'
    trains = False  # nothing is learned from the stream
    relative_cost = 3.7  # methods.joint.epochs passes over every environment: 741 s on 1 thread on v6 (fine-tuning 201)

    @staticmethod
    def check_config(cfg: dict) -> None:
        if cfg['pretrain']['environments'] != 'first':
            raise ConfigError('key pretrain.environments: method joint starts from the first environment\'s '
                              'offline model and trains on every environment itself (methods.joint); leave '
                              'pretrain.environments=first')

    def __init__(self, *args, **kw):
        super().__init__(*args, **kw)
        self.fit_state = None  # while fit runs: where it is ({'t', 'order', 'desc'}), saved in checkpoints

    def fit(self, sequences: list, save: Callable[[], None] | None = None) -> None:
        """Train on every environment's training sequence (datasets.cache.BevSequence); environment k's frames
        get env id k. Resumes from self.fit_state when a mid-fit checkpoint set it (load_state_dict)."""
        resume, self.fit_state = self.fit_state, None
        first = np.cumsum([0] + [len(q) for q in sequences])  # frame id of each sequence's first frame
        descs = resume['desc'] if resume else [self.embed(q.images) for q in sequences]
        parts = [Items.of_sequence(q, k, descs[k], int(first[k])) for k, q in enumerate(sequences)]
        pairs = np.concatenate([self._pairs(p) for p in parts])       # (P, 2) frame ids (query, positive)
        sides = np.concatenate([pairs, pairs[:, ::-1]])                # (2P, 2): each frame of a pair as anchor
        frames = Items.concat(parts)                                   # row = frame id; images not copied
        b, m = self.ocl['batch_size'], min(self.mem['size'], len(frames))
        steps_per_epoch = math.ceil(len(sides) / b)
        total, every = self.hp['epochs'] * steps_per_epoch, self.ocl['ckpt_every']
        t0, order = (int(resume['t']), np.asarray(resume['order'])) if resume else (0, None)
        if resume:
            print(f'joint: fit resumed at step {t0} of {total}')
        bar = tqdm(total=total, initial=t0, desc='joint', unit='step', disable=not self.cfg['progress'])
        for t in range(t0, total):
            if t % steps_per_epoch == 0:
                order = self.rng.permutation(len(sides))
            if t and t % self.mem['refresh_every'] == 0:  # as the memories refresh theirs
                for p in parts:
                    p.desc = self.embed(p.images)
                frames = Items.concat(parts)
            anchor, positive = sides[order[(t % steps_per_epoch) * b:][:b]].T
            k = len(anchor)
            pool = frames.take(np.concatenate([anchor, positive, self.rng.choice(len(frames), size=m, replace=False)]))
            pool.partner[:2 * k] = np.concatenate([np.arange(k, 2 * k), np.arange(k)])
            batch = self.mine(pool, np.arange(k), 'stm')
            if batch is not None:
                self.train_step(batch)
            bar.update()
            if save is not None and every and (t + 1) % every == 0 and t + 1 < total:
                self.fit_state = {'t': t + 1, 'order': order, 'desc': [p.desc for p in parts]}
                save()
                self.fit_state = None
        bar.close()

    def extra_state(self) -> dict:
        return {'fit': self.fit_state}

    def load_extra_state(self, sd: dict) -> None:
        self.fit_state = numpy_tree(sd['fit']) if sd.get('fit') is not None else None

    def _pairs(self, frames: Items) -> np.ndarray:
        """(P, 2) frame ids (query, positive) of the pairs that the stream's PairFormer forms in one sequence."""
        former, pairs = PairFormer(self.mem['tau_min_m'], self.mem['tau_pos_m']), []
        for i in range(len(frames)):
            pair = former.push(frames.take([i]))
            if pair is not None:
                pairs.append(pair.frame_id)
        return np.array(pairs, dtype=np.int64).reshape(-1, 2)
