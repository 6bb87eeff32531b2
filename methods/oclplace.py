"""OCLPlace (paper Sec. IV): a short-term memory for fast consolidation and a long-term memory of hard
triplets, replayed together with loop-aware mining and the lazy triplet loss.

Per stream batch (methods.base.Method.observe): new frames form pairs and enter the STM by reservoir
sampling; every memory.refresh_every frames the STM descriptors are re-embedded (feature refreshing); every
methods.oclplace.forget_every frames one pass of Algorithm 1 runs: PCA (Eq. 7), hardness (Eq. 8-12),
pairs with hardness <= 0 are forgotten and triplets with h > tau_hard go to the LTM unit of their
environment; then ocl.steps_per_batch optimiser steps on a batch of ocl.batch_size anchors, a share
methods.oclplace.ltm_share of them from the LTM, positives and K negatives mined over STM and LTM together
(Eq. 14-16). After each environment the LTM is consolidated: every triplet is re-scored with the current
network and the hardest are kept within the global budget (methods.oclplace.ltm_budget, 0 = memory.size),
balanced across environments.

Ablation switches (Table III) and what each falls back to:
- loop_aware_mining=false: the positive is always the stored partner (plain pair replay, no loop positives).
- memory_forgetting=false: no pruning; the STM is a pure reservoir (Alg. 1 still scores it for the LTM).
- hardness_consolidation=false: the LTM receives as many triplets as the hardness rule would have chosen,
  but drawn uniformly among the STM items that have a valid negative; full units and the end-of-environment
  budget keep a uniformly random subset instead of the hardest (the LTM is still re-embedded then).
A triplet (identified by its anchor and negative frames) enters the LTM once: hard pairs stay hard across
forgetting passes and would otherwise fill a unit with copies. Scores stored at insertion use the full cached
descriptors, like the consolidation pass. LTM descriptors used for mining are those computed at insertion or
at the last consolidation. Memory budget: the STM holds M images and each LTM unit up to M triplets (the
paper: "each long-term memory unit is assigned the same capacity as M^s"), cut to ltm_budget triplets in
total after each environment, so OCLPlace stores more images than ER at the same M, as in the paper.
"""
from __future__ import annotations

import numpy as np

from memory.hardness import forgetting_step
from memory.long_term import ANCHOR, LongTermMemory, budget_keep
from methods.base import Method, Pool, TripletBatch, merge_batches, numpy_tree


class OCLPlace(Method):
    name = 'oclplace'

    def __init__(self, model, cfg, image_shape, device, rng):
        super().__init__(model, cfg, image_shape, device, rng)
        self.ltm = LongTermMemory(self.mem['size'], image_shape, self.dim, rng)

    # ---- Algorithm 1: memory forgetting and hardness-aware consolidation ----
    def maintain(self, before: int, after: int) -> None:
        every = self.hp['forget_every']
        if after // every > before // every and self.stm.n_pairs >= 2:
            self.forget_and_consolidate()

    def forget_and_consolidate(self) -> None:
        hp = self.hp
        # tau_hard=-inf returns every item that has a valid negative, with its hardest negative j*.
        res = forgetting_step(self.stm.desc, self.stm.positions, self.stm.env, self.rng, self.mem['margin'],
                              self.mem['tau_neg_m'], -np.inf, hp['pca_dim'])
        hard = res.triplet_hardness > hp['tau_hard']  # selection in the PCA space, as Alg. 1 line 13
        if hp['hardness_consolidation']:
            pick = np.flatnonzero(hard)
        else:
            pick = self.rng.choice(len(res.anchors), size=int(hard.sum()), replace=False)
        a, p, n = res.anchors[pick], res.positives[pick], res.negatives[pick]
        keep = self._not_in_ltm(a, n)  # a hard pair stays hard across passes: store each triplet once
        a, p, n = a[keep], p[keep], n[keep]
        if len(a):
            z = self.stm.desc
            if hp['hardness_consolidation']:
                # scored like consolidate() does (full descriptors), so a unit compares like with like
                score = (self.mem['margin'] + ((z[a] - z[p]) ** 2).sum(1) - ((z[a] - z[n]) ** 2).sum(1))
            else:
                score = self.rng.random(len(a))  # random scores: full units keep a uniform subset
            fr = self.stm.frames
            self.ltm.add(fr(a), fr(p), fr(n), score.astype(np.float64))
        if hp['memory_forgetting'] and len(res.prune_pairs):
            self.stm.remove_pairs(res.prune_pairs)  # after copying the triplets out: this re-indexes

    def _not_in_ltm(self, anchors: np.ndarray, negatives: np.ndarray) -> np.ndarray:
        """Mask of STM triplets (anchor, negative item indices) not stored in the LTM yet; frames are
        identified by (environment, timestamp), which is unique within a stream."""
        stored = {(int(e[0]), float(t[0]), int(e[2]), float(t[2])) for e, t in zip(self.ltm.env, self.ltm.times)}
        env, times = self.stm.env, self.stm.times
        return np.array([(int(env[i]), float(times[i]), int(env[j]), float(times[j])) not in stored
                         for i, j in zip(anchors, negatives)], dtype=bool)

    def end_env(self, env: int) -> None:
        if not len(self.ltm):
            return
        budget = self.hp['ltm_budget'] or self.mem['size']
        if self.hp['hardness_consolidation']:
            self.ltm.consolidate(self.embed, self.mem['margin'], budget)
        else:  # the ablation re-embeds like the full method, then downsamples uniformly with the same balance
            self.ltm.consolidate(self.embed, self.mem['margin'], len(self.ltm))
            keep = budget_keep(self.ltm.env[:, ANCHOR], self.rng.random(len(self.ltm)), self.ltm.n_units, budget)
            state = self.ltm.state_dict()
            for k in ('images', 'positions', 'times', 'env', 'desc', 'hardness'):
                state[k] = state[k][keep]
            self.ltm.load_state_dict(state)

    # ---- replay batch: STM + LTM anchors, loop-aware mining over both ----
    def make_batch(self) -> TripletBatch | None:
        stm = self.stm_pool()
        if stm is None:
            return None
        b = self.ocl['batch_size']
        n_ltm = min(len(self.ltm), int(round(self.hp['ltm_share'] * b)))
        pool = stm
        if n_ltm:
            frames, partner = self.ltm.items()
            pool = Pool.concat([stm, Pool(images=frames.images, positions=frames.positions, times=frames.times,
                                          env=frames.env, desc=frames.desc, partner=partner)])
        stm_anchors = self.rng.choice(len(stm.times), size=min(b - n_ltm, len(stm.times)), replace=False)
        ltm_anchors = len(stm.times) + 3 * self.ltm.sample(n_ltm, self.rng) + ANCHOR
        loop = self.hp['loop_aware_mining']
        return merge_batches([self.mine(pool, stm_anchors, 'stm', loop_aware=loop),
                              self.mine(pool, ltm_anchors, 'ltm', loop_aware=loop)])

    def extra_state(self) -> dict:
        return {'ltm': self.ltm.state_dict()}

    def load_extra_state(self, sd: dict) -> None:
        self.ltm.load_state_dict(numpy_tree(sd['ltm']))
