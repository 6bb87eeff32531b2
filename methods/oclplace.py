"""OCLPlace (paper Sec. IV): a short-term memory for fast consolidation and a long-term memory of hard
triplets, replayed together with loop-aware mining and the lazy triplet loss.

Per stream batch (methods.base.Method.observe): new frames form pairs and enter the STM by reservoir
sampling; every memory.refresh_every frames the STM descriptors are re-embedded (feature refreshing); every
methods.oclplace.forget_every frames one pass of Algorithm 1 runs: exact PCA (Eq. 7), hardness
(Eq. 8-12), pairs with hardness <= 0 are forgotten (also those without any valid negative, h = -inf, as
line 12 reads: they cannot form a triplet) and triplets with h > tau_hard go to the LTM unit of their
environment; then ocl.steps_per_batch optimiser steps on a batch of ocl.batch_size anchors, a share
methods.oclplace.ltm_share of them from the LTM, positives and K negatives mined over STM and LTM together
(Eq. 14-16; over the STM alone while the batch has no LTM anchor), K distinct negative frames per anchor. After each environment the LTM is consolidated: every triplet is re-scored with the current
network and the hardest are kept within the global budget (methods.oclplace.ltm_budget, 0 = memory.size),
balanced across environments. methods.oclplace.current_share (default 0, the paper) is an extension: that share
of each batch's anchors are the newest stream pairs (ER's current batch), the rest STM and LTM as above.

Ablation switches (Table III) and what each falls back to:
- loop_aware_mining=false: the positive is always the stored partner (plain pair replay, no loop positives).
- memory_forgetting=false: no pruning; the STM is a pure reservoir (Alg. 1 still scores it for the LTM).
- hardness_consolidation=false: the LTM receives as many triplets as the hardness rule would have chosen,
  but drawn uniformly among the STM items that have a valid negative; full units and the end-of-environment
  budget keep a uniformly random subset instead of the hardest (the LTM is still re-embedded then).
A triplet (identified by the frame ids of its anchor, positive and negative) that the LTM holds is not added
again: hard pairs stay hard across forgetting passes and would otherwise fill a unit with copies (an evicted
or budget-dropped triplet may come back later). Scores stored at insertion
use the full cached descriptors, like the consolidation pass (one formula, memory.hardness.triplet_hardness). LTM descriptors used for mining are those computed at insertion or
at the last consolidation. Memory budget: the STM holds M images and each LTM unit up to M triplets (the
paper: "each long-term memory unit is assigned the same capacity as M^s"), cut to ltm_budget triplets in
total after each environment, so OCLPlace stores more images than ER at the same M, as in the paper.
"""
from __future__ import annotations

import numpy as np

from memory.batches import TripletBatch, merge_batches
from memory.hardness import forgetting_step, triplet_hardness
from memory.items import Items
from memory.long_term import ANCHOR, NEGATIVE, POSITIVE, LongTermMemory, budget_keep
from methods.base import Method, numpy_tree
from utils.config import ConfigError


class OCLPlace(Method):
    name = 'oclplace'
    relative_cost = 1.2  # feature refreshing, hardness scoring and mining (v6: 240 s, fine-tuning 201)

    def __init__(self, model, cfg, image_shape, device, rng):
        super().__init__(model, cfg, image_shape, device, rng)
        self.ltm = LongTermMemory(self.mem['size'], image_shape, self.dim, rng)

    @staticmethod
    def check_config(cfg: dict) -> None:
        hp = cfg['methods']['oclplace']
        if hp['ltm_share'] + hp['current_share'] > 1:
            raise ConfigError(f"keys methods.oclplace.ltm_share ({hp['ltm_share']}) and current_share "
                              f"({hp['current_share']}): their sum is a share of one batch and must be <= 1")

    # ---- Algorithm 1: memory forgetting and hardness-aware consolidation ----
    def maintain(self, before: int, after: int) -> None:
        every = self.hp['forget_every']
        if after // every > before // every and self.stm.n_pairs >= 2:
            self.forget_and_consolidate()

    def forget_and_consolidate(self) -> None:
        hp, items = self.hp, self.stm.items
        res = forgetting_step(items.desc, items.positions, items.env, self.mem['margin'], self.mem['tau_neg_m'],
                              hp['pca_dim'], items.frame_id)
        judged = np.flatnonzero(np.isfinite(res.item_hardness))  # items with a valid negative
        hard = judged[res.item_hardness[judged] > hp['tau_hard']]  # selection in the PCA space (line 13)
        if hp['hardness_consolidation']:
            pick = hard
        else:  # as many triplets as the rule chose, drawn uniformly among the items that can form one
            pick = np.sort(self.rng.choice(judged, size=len(hard), replace=False))
        triplets = items.take(np.stack([pick, pick ^ 1, res.hardest[pick]], axis=1).ravel())  # (3T rows)
        new = ~self.ltm.contains(triplets)  # a hard pair stays hard across passes: store each triplet once
        triplets = triplets.take(np.flatnonzero(np.repeat(new, 3)))
        if len(triplets):
            z = triplets.desc
            if hp['hardness_consolidation']:  # scored like the consolidation pass: full descriptors
                score = triplet_hardness(z[ANCHOR::3], z[POSITIVE::3], z[NEGATIVE::3], self.mem['margin'])
            else:
                score = self.rng.random(len(triplets) // 3)  # random scores: full units keep a uniform subset
            inserted, evicted = self.ltm.add(triplets, score)
            self.counters['ltm_inserted'] += inserted
            self.counters['ltm_evicted'] += evicted
        self.counters['forget_passes'] += 1
        if hp['memory_forgetting'] and len(res.prune_pairs):
            self.stm.remove_pairs(res.prune_pairs)  # after copying the triplets out: this re-indexes
            self.counters['pairs_pruned'] += len(res.prune_pairs)

    def end_env(self, env: int) -> None:
        if not len(self.ltm):
            return
        budget = self.hp['ltm_budget'] or self.mem['size']
        before = len(self.ltm)
        if self.hp['hardness_consolidation']:
            self.ltm.consolidate(self.embed, self.mem['margin'], budget)
        else:  # the ablation re-embeds like the full method, then downsamples uniformly with the same balance
            self.ltm.rescore(self.embed, self.mem['margin'])
            self.ltm.keep(budget_keep(self.ltm.unit_of, self.rng.random(len(self.ltm)), self.ltm.n_units, budget))
        self.counters['ltm_budget_dropped'] += before - len(self.ltm)

    # ---- replay batch: STM + LTM anchors, loop-aware mining over both ----
    def make_batch(self) -> TripletBatch | None:
        stm = self.stm_items()
        if stm is None:
            return None
        b = self.ocl['batch_size']
        # current_share > 0 (not in the paper): the newest stream pairs as anchors, as in ER's current batch
        current = self.recent.items() if self.hp['current_share'] > 0 else None
        cur_anchors = self.recent.newest_anchors(0 if current is None else int(round(self.hp['current_share'] * b)))
        n_ltm = min(len(self.ltm), int(round(self.hp['ltm_share'] * b)))
        parts = [p for p in (current, stm, self.ltm.items if n_ltm else None) if p is not None]
        pool = Items.concat(parts) if len(parts) > 1 else stm  # mining knows repeated frames by frame id
        at = 0 if current is None else len(current)  # pool rows: [current | STM | LTM]
        n_stm = min(b - n_ltm - len(cur_anchors), len(stm))
        stm_anchors = at + self.rng.choice(len(stm), size=n_stm, replace=False)
        ltm_anchors = at + len(stm) + 3 * self.ltm.sample(n_ltm, self.rng) + ANCHOR
        loop = self.hp['loop_aware_mining']
        return merge_batches([self.mine(pool, cur_anchors, 'current', loop_aware=loop),
                              self.mine(pool, stm_anchors, 'stm', loop_aware=loop),
                              self.mine(pool, ltm_anchors, 'ltm', loop_aware=loop)])

    def extra_state(self) -> dict:
        return {'ltm': self.ltm.state_dict()}

    def load_extra_state(self, sd: dict) -> None:
        self.ltm.load_state_dict(numpy_tree(sd['ltm']))
