"""The method contract shared by OCLPlace and the baselines.

run_ocl.py only streams frames; a method owns the network, the optimiser and its memories:

    begin_env(env)            a new environment's stream starts (teacher copies, memory resets, ...)
    observe(frames) -> dict   one stream batch: pair formation, memory insertion, optimiser steps; returns logs
    end_env(env)              the stream of env ended (Fisher normalisation, LTM consolidation, ...)
    embed(images) -> (n, D)   descriptors in eval mode, for evaluation and memory refreshing
    counters                  what each mechanism did in the current environment (results.json "mechanisms")
    state_dict() / load_state_dict(sd)   everything needed to resume mid-stream exactly

Every method uses the same stream, pair formation, negative mining, loss and batch size (the paper's "we use
negative mining for all the methods", Sec. VI): pair formation (memory.short_term.PairFormer) over the causal
history of the current environment; a short-term memory of pairs (reservoir, Sec. IV-B1); `recent`, the
newest ocl.batch_size pairs of the stream (the "current batch" of replay methods); `mine(pool, anchors)`,
positives and K distinct hardest negatives (memory.batches); `train_step(batch)`, the lazy triplet loss
(Eq. 17) plus the method's regularisers, one Adam step. Subclasses override `make_batch`, `regularizers`,
`adjust_gradients` and the hooks.
"""
from __future__ import annotations

import time
from typing import Callable

import numpy as np
import torch

from memory.batches import TripletBatch, mine_triplets
from memory.items import Items
from memory.mining import BRANCH_NAMES
from memory.short_term import PairFormer, RecentPairs, ShortTermMemory
from models.bevplace import autocast, embed_images, network_input
from models.losses import lazy_triplet_loss

# Per-environment mechanism counters (sums; results.json "mechanisms", one dict per online environment).
COUNTERS = ('frames', 'pairs_formed', 'stm_written', 'stm_replaced', 'stm_dropped', 'forget_passes',
            'pairs_pruned', 'ltm_inserted', 'ltm_evicted', 'ltm_budget_dropped', 'steps', 'anchors',
            *(f'positives_{b}' for b in BRANCH_NAMES[1:]), 'negatives', 'anchors_with_k_negatives')


class Method:
    name = 'base'
    trains = True  # source_only sets False: no optimiser steps, no memory
    relative_cost = 1.0  # a run's wall time against fine-tuning's (quick preset): sweep.py starts long runs first
    counter_names = COUNTERS  # a method may count more of what it does (A-GEM: its projected steps)

    def __init__(self, model: torch.nn.Module, cfg: dict, image_shape: tuple[int, int], device: torch.device,
                 rng: np.random.Generator):
        self.model, self.cfg, self.device, self.rng = model, cfg, device, rng
        self.hp = cfg['methods'].get(self.name, {})
        self.mem, self.ocl = cfg['memory'], cfg['ocl']
        self.dim = model.descriptor_dim
        self.opt = torch.optim.Adam(model.parameters(), lr=self.ocl['lr'])
        self.stm = ShortTermMemory(self.mem['size'], image_shape, self.dim, rng)
        self.pairs = PairFormer(self.mem['tau_min_m'], self.mem['tau_pos_m'])
        self.recent = RecentPairs(self.ocl['batch_size'])  # newest (query, positive) pairs of the stream
        self.env, self.frames_seen, self.steps = 0, 0, 0  # frames_seen also numbers the frames (frame_id)
        self.counters = dict.fromkeys(self.counter_names, 0)
        # None: loop positives by position (the protocol's ground truth); loop_closure.py sets its verified
        # loops here, since odometry positions drift (memory.mining.LoopGate)
        self.loop_gate = None
        # wall seconds per phase of observe(), for logs and bench.py (not part of the state)
        self.timers = dict.fromkeys(('embed', 'refresh', 'memory', 'mining', 'train'), 0.0)

    @staticmethod
    def check_config(cfg: dict) -> None:
        """Raise ConfigError when `cfg` cannot run this method; run_ocl.py calls it before any work."""

    # ---- hooks ----
    def begin_env(self, env: int) -> None:
        # The PairFormer never pairs frames of different environments, so it needs no reset here.
        self.env = env
        self.recent.clear()
        self.counters = dict.fromkeys(self.counter_names, 0)

    def end_env(self, env: int) -> None:
        pass

    def fit(self, sequences: list, save: Callable[[], None] | None = None) -> None:
        """Before the first evaluation, with every environment's training sequence: the joint upper bound
        trains on them here; the online methods see them only as streams. A long fit calls `save` (run_ocl.py:
        write last.pth) every ocl.ckpt_every training steps, with its progress in state_dict(), so a killed run
        resumes mid-fit."""

    # ---- the online step ----
    def observe(self, frames: list) -> dict:
        """One stream batch: `frames` are stream frames (image (S, S) uint8, position (3,) m, time s, env)."""
        if not self.trains:
            return {}
        t0 = time.perf_counter()
        new = Items.of_frames(frames, self.embed(np.stack([f.image for f in frames])), self.frames_seen)
        t1 = time.perf_counter()
        for i in range(len(new)):
            self.insert(new.take([i]))
        before = self.frames_seen
        self.frames_seen += len(frames)
        self.counters['frames'] += len(frames)
        t2 = time.perf_counter()
        if self.frames_seen // self.mem['refresh_every'] > before // self.mem['refresh_every']:
            self.refresh()
        t3 = time.perf_counter()
        self.maintain(before, self.frames_seen)
        self.timers['embed'] += t1 - t0
        self.timers['refresh'] += t3 - t2
        self.timers['memory'] += (t2 - t1) + (time.perf_counter() - t3)
        logs = {}
        for _ in range(self.ocl['steps_per_batch']):
            t0 = time.perf_counter()
            batch = self.make_batch()
            t1 = time.perf_counter()
            self.timers['mining'] += t1 - t0
            if batch is None:
                break
            self.count_batch(batch)
            logs = self.train_step(batch)
            self.timers['train'] += time.perf_counter() - t1
        return logs

    def insert(self, frame: Items) -> None:
        """Form a pair of `frame` (1 row) with an earlier frame of this environment (if any) and offer it
        to the STM."""
        pair = self.pairs.push(frame)
        if pair is None:
            return
        self.recent.append(pair)
        full = self.stm.n_pairs == self.stm.capacity_pairs
        slot = self.stm.add_pair(pair)
        self.counters['pairs_formed'] += 1
        self.counters['stm_dropped' if slot is None else 'stm_replaced' if full else 'stm_written'] += 1

    def count_batch(self, batch: TripletBatch) -> None:
        """Mechanism counters of one training batch: positives by rule of Eq. 16, distinct negatives."""
        c = self.counters
        c['steps'] += 1
        c['anchors'] += len(batch)
        for code, name in enumerate(BRANCH_NAMES[1:], start=1):
            c[f'positives_{name}'] += int(np.count_nonzero(batch.branch == code))
        n_valid = batch.valid.sum(axis=1)  # distinct frames by construction (memory.mining)
        c['negatives'] += int(n_valid.sum())
        c['anchors_with_k_negatives'] += int(np.count_nonzero(n_valid == batch.valid.shape[1]))

    def maintain(self, before: int, after: int) -> None:
        """Periodic memory work after insertion and before training (OCLPlace's forgetting pass);
        `before`/`after` are the frame counts around this stream batch."""

    def refresh(self) -> None:
        """Feature refreshing (Sec. IV-B3): cached descriptors follow the drifting network."""
        self.stm.refresh(self.embed)

    def make_batch(self) -> TripletBatch | None:
        """Default: ocl.batch_size anchors drawn from the STM, mined within the STM."""
        pool = self.stm_items()
        if pool is None:
            return None
        anchors = self.rng.choice(len(pool), size=min(self.ocl['batch_size'], len(pool)), replace=False)
        return self.mine(pool, anchors, 'stm')

    def mine(self, pool: Items, anchors: np.ndarray, source: str, loop_aware: bool = False) -> TripletBatch | None:
        return mine_triplets(pool, anchors, self.mem['tau_pos_m'], self.mem['tau_neg_m'], self.mem['negatives'],
                             self.hp.get('gamma_s', 0.0), loop_aware, source, self.loop_gate)

    def stm_items(self) -> Items | None:
        """The STM's items, or None while it holds fewer than one pair."""
        return self.stm.items if len(self.stm) >= 2 else None

    def forward(self, images: np.ndarray) -> torch.Tensor:
        """(n, S, S) uint8 -> (n, D) float32 descriptors in the model's current mode (config `precision`:
        bf16 autocast; `channels_last`: NHWC inputs). The losses are computed in float32."""
        with autocast(self.device, self.cfg['precision']):
            return self.model(network_input(images, self.device, self.cfg['channels_last'])).float()

    def train_step(self, batch: TripletBatch) -> dict:
        self.model.train()
        z = self.forward(batch.images)  # (U, D)
        terms = {'triplet': lazy_triplet_loss(z[batch.anchor], z[batch.positive], z[batch.negatives],
                                              margin=self.mem['margin'],
                                              neg_mask=torch.from_numpy(batch.valid).to(z.device))}
        terms.update(self.regularizers(batch, z))
        total = sum(terms.values())
        self.opt.zero_grad()
        total.backward()
        self.adjust_gradients()
        self.opt.step()
        self.steps += 1
        return {k: float(v.detach()) for k, v in terms.items()}

    def regularizers(self, batch: TripletBatch, z: torch.Tensor) -> dict:
        """Extra loss terms (LwF, EWC++, InCloud); name -> scalar tensor."""
        return {}

    def adjust_gradients(self) -> None:
        """Edit the gradients between backward and step (A-GEM)."""

    def embed(self, images: np.ndarray) -> np.ndarray:
        """(n, S, S) uint8 -> (n, D) float32 descriptors in eval mode (BatchNorm running statistics)."""
        return embed_images(self.model, images, self.device, self.ocl['eval_batch'],
                            precision=self.cfg['precision'], channels_last=self.cfg['channels_last'])

    # ---- checkpointing ----
    def state_dict(self) -> dict:
        return {'model': self.model.state_dict(), 'optimizer': self.opt.state_dict(),
                'stm': self.stm.state_dict(), 'pairs': self.pairs.state_dict(),
                'recent': self.recent.state_dict(), 'env': self.env, 'frames_seen': self.frames_seen,
                'steps': self.steps, 'counters': dict(self.counters), 'extra': self.extra_state()}

    def load_state_dict(self, sd: dict) -> None:
        self.model.load_state_dict(sd['model'])
        self.opt.load_state_dict(sd['optimizer'])
        self.stm.load_state_dict(numpy_tree(sd['stm']))
        self.pairs.load_state_dict(numpy_tree(sd['pairs']))
        self.recent.load_state_dict(numpy_tree(sd['recent']))
        self.env, self.frames_seen, self.steps = sd['env'], sd['frames_seen'], sd['steps']
        # a counter added since the checkpoint was written starts at 0
        self.counters = {**dict.fromkeys(self.counter_names, 0), **{k: int(v) for k, v in sd['counters'].items()}}
        self.load_extra_state(sd['extra'])

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, sd: dict) -> None:
        pass


def numpy_tree(obj):
    """Checkpoints hold tensors (utils.io, for torch.load(weights_only=True)); memories want numpy."""
    if isinstance(obj, dict):
        return {k: numpy_tree(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [numpy_tree(v) for v in obj]
    return obj.numpy() if hasattr(obj, 'numpy') else obj

