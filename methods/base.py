"""The method contract shared by OCLPlace and the baselines (STYLE.md §3.4).

run_ocl.py only streams frames; a method owns the network, the optimiser and its memories:

    begin_env(env)            a new environment's stream starts (teacher copies, memory resets, ...)
    observe(frames) -> dict   one stream batch: pair formation, memory insertion, optimiser steps; returns logs
    end_env(env)              the stream of env ended (Fisher normalisation, LTM consolidation, ...)
    embed(images) -> (n, D)   descriptors in eval mode, for evaluation and memory refreshing
    state_dict() / load_state_dict(sd)   everything needed to resume mid-stream exactly

Shared mechanics live here so every method uses the same stream, pair formation, negative mining, loss and
batch size (continual_learning.md §5.7, "equal settings"):
- pair formation (memory.short_term.PairFormer) over the causal history of the current environment;
- a short-term memory of pairs (reservoir, Sec. IV-B1);
- `recent`: the newest pairs of the stream (the "current batch" of replay methods), ocl.batch_size of them;
- `mine(pool, anchors)`: positives and K hardest negatives (Eq. 14-16 and the negative-mining paragraph);
- `train_step(batch)`: lazy triplet loss (Eq. 17) + the method's regularisers, one Adam step.
Subclasses override `make_batch`, `regularizers`, `adjust_gradients` and the hooks.
"""
from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import torch

from datasets.stream import Frame
from memory.mining import mine_negatives, select_positives
from memory.rows import RowStack
from memory.short_term import Frame as MemFrame
from memory.short_term import PairFormer, ShortTermMemory
from models.bev import to_network_input
from models.losses import lazy_triplet_loss
from utils.runtime import embed_images


@dataclass
class Pool:
    """Items triplets can be mined from: images and their metadata, one row per item."""
    images: np.ndarray | RowStack  # (n, S, S) uint8
    positions: np.ndarray          # (n, 3) m
    times: np.ndarray              # (n,) s
    env: np.ndarray                # (n,) int
    desc: np.ndarray | RowStack    # (n, D) float32 cached descriptors
    partner: np.ndarray            # (n,) int, index of the paired item in this pool, -1 when none

    @staticmethod
    def concat(pools: list['Pool']) -> 'Pool':
        """One pool of all items. Images and descriptors stay where they are (RowStack, no copy: they are
        most of the memory's bytes); the small metadata arrays are concatenated."""
        offsets = np.cumsum([0] + [len(p.times) for p in pools[:-1]])
        partner = np.concatenate([np.where(p.partner >= 0, p.partner + o, -1) for p, o in zip(pools, offsets)])
        return Pool(images=RowStack([p.images for p in pools]),
                    positions=np.concatenate([p.positions for p in pools]),
                    times=np.concatenate([p.times for p in pools]), env=np.concatenate([p.env for p in pools]),
                    desc=RowStack([p.desc for p in pools]), partner=partner)


@dataclass
class TripletBatch:
    images: np.ndarray     # (U, S, S) uint8, every image the batch needs once
    anchor: np.ndarray     # (B,) index into images
    positive: np.ndarray   # (B,)
    negatives: np.ndarray  # (B, K)
    valid: np.ndarray      # (B, K) bool, False for padding where fewer than K negatives exist
    source: np.ndarray     # (B,) str tag per triplet ('current', 'stm', 'ltm', ...), for logs and tests


def pool_triplets(pool: Pool, anchors: np.ndarray, tau_pos_m: float, tau_neg_m: float, k: int,
                  gamma_s: float, loop_aware: bool, source: str) -> TripletBatch | None:
    """Mine (positive, K negatives) for pool rows `anchors`; anchors without a positive are dropped."""
    if len(anchors) == 0:
        return None
    pos, _ = select_positives(anchors, pool.positions, pool.times, pool.env, pool.partner, tau_pos_m,
                              gamma_s, loop_aware=loop_aware)
    keep = pos >= 0
    anchors, pos = anchors[keep], pos[keep]
    if len(anchors) == 0:
        return None
    neg, valid = mine_negatives(anchors, pos, pool.desc, pool.positions, pool.env, tau_neg_m, k)
    neg = np.where(valid, neg, anchors[:, None])  # padding points at the anchor; the loss masks it out
    used, inverse = np.unique(np.concatenate([anchors, pos, neg.ravel()]), return_inverse=True)
    b = len(anchors)
    return TripletBatch(images=pool.images[used], anchor=inverse[:b], positive=inverse[b:2 * b],
                        negatives=inverse[2 * b:].reshape(b, k), valid=valid,
                        source=np.full(b, source, dtype=object))


def merge_batches(batches: list[TripletBatch | None]) -> TripletBatch | None:
    batches = [b for b in batches if b is not None]
    if not batches:
        return None
    offsets = np.cumsum([0] + [len(b.images) for b in batches[:-1]])
    return TripletBatch(images=np.concatenate([b.images for b in batches]),
                        anchor=np.concatenate([b.anchor + o for b, o in zip(batches, offsets)]),
                        positive=np.concatenate([b.positive + o for b, o in zip(batches, offsets)]),
                        negatives=np.concatenate([b.negatives + o for b, o in zip(batches, offsets)]),
                        valid=np.concatenate([b.valid for b in batches]),
                        source=np.concatenate([b.source for b in batches]))


class Method:
    name = 'base'
    trains = True  # source_only sets False: no optimiser steps, no memory

    def __init__(self, model: torch.nn.Module, cfg: dict, image_shape: tuple[int, int], device: torch.device,
                 rng: np.random.Generator):
        self.model, self.cfg, self.device, self.rng = model, cfg, device, rng
        self.hp = cfg['methods'].get(self.name, {})
        self.mem, self.ocl = cfg['memory'], cfg['ocl']
        self.dim = model.pooling.centroids.numel()
        self.opt = torch.optim.Adam(model.parameters(), lr=self.ocl['lr'])
        self.stm = ShortTermMemory(self.mem['size'], image_shape, self.dim, rng)
        self.pairs = PairFormer(self.mem['tau_min_m'], self.mem['tau_pos_m'])
        self.recent: deque = deque(maxlen=self.ocl['batch_size'])  # newest (query, positive) frame pairs
        self.env, self.frames_seen, self.steps = 0, 0, 0
        # wall seconds per phase of observe(), for logs and bench.py (not part of the state)
        self.timers = dict.fromkeys(('embed', 'refresh', 'memory', 'mining', 'train'), 0.0)

    # ---- hooks ----
    def begin_env(self, env: int) -> None:
        # The PairFormer never pairs frames of different environments, so it needs no reset here.
        self.env = env
        self.recent.clear()

    def end_env(self, env: int) -> None:
        pass

    # ---- the online step ----
    def observe(self, frames: list[Frame]) -> dict:
        if not self.trains:
            return {}
        t0 = time.perf_counter()
        desc = self.embed(np.stack([f.image for f in frames]))
        t1 = time.perf_counter()
        for f, z in zip(frames, desc):
            self.insert(f, z)
        before = self.frames_seen
        self.frames_seen += len(frames)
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
            logs = self.train_step(batch)
            self.timers['train'] += time.perf_counter() - t1
        return logs

    def insert(self, frame: Frame, desc: np.ndarray) -> None:
        """Form a pair with an earlier frame of this environment (if any) and offer it to the STM."""
        item = MemFrame(image=frame.image, position=frame.position, time=frame.time, env=frame.env, desc=desc)
        partner = self.pairs.push(item)
        if partner is not None:
            self.recent.append((item, partner))
            self.stm.add_pair(item, partner)

    def maintain(self, before: int, after: int) -> None:
        """Periodic memory work after insertion and before training (OCLPlace's forgetting pass);
        `before`/`after` are the frame counts around this stream batch."""

    def refresh(self) -> None:
        """Feature refreshing (Sec. IV-B3): cached descriptors follow the drifting network."""
        self.stm.refresh(self.embed)

    def make_batch(self) -> TripletBatch | None:
        """Default: ocl.batch_size anchors drawn from the STM, mined within the STM."""
        pool = self.stm_pool()
        if pool is None:
            return None
        anchors = self.rng.choice(len(pool.times), size=min(self.ocl['batch_size'], len(pool.times)),
                                  replace=False)
        return self.mine(pool, anchors, 'stm')

    def mine(self, pool: Pool, anchors: np.ndarray, source: str, loop_aware: bool = False) -> TripletBatch | None:
        return pool_triplets(pool, np.asarray(anchors), self.mem['tau_pos_m'], self.mem['tau_neg_m'],
                             self.mem['negatives'], self.hp.get('gamma_s', 0.0), loop_aware, source)

    def stm_pool(self) -> Pool | None:
        n = len(self.stm)
        if n < 2:
            return None
        idx = np.arange(n)
        return Pool(images=self.stm.images[:n], positions=self.stm.positions[:n], times=self.stm.times[:n],
                    env=self.stm.env[:n], desc=self.stm.desc[:n], partner=idx ^ 1)

    def recent_pool(self) -> Pool | None:
        """The newest pairs as a pool (2 items per pair, partners adjacent)."""
        if not self.recent:
            return None
        items = [it for pair in self.recent for it in pair]
        return Pool(images=np.stack([it.image for it in items]), positions=np.stack([it.position for it in items]),
                    times=np.array([it.time for it in items], dtype=np.float64),
                    env=np.array([it.env for it in items]),
                    desc=np.stack([it.desc for it in items]).astype(np.float32),
                    partner=np.arange(len(items)) ^ 1)

    def forward(self, images: np.ndarray) -> torch.Tensor:
        return self.model(to_network_input(images).to(self.device))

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
        return embed_images(self.model, images, self.device, self.ocl['eval_batch'])

    # ---- checkpointing ----
    def state_dict(self) -> dict:
        return {'model': self.model.state_dict(), 'optimizer': self.opt.state_dict(),
                'stm': self.stm.state_dict(), 'pairs': self.pairs.state_dict(),
                'recent': [[f._asdict() for f in p] for p in self.recent], 'env': self.env,
                'frames_seen': self.frames_seen, 'steps': self.steps, 'extra': self.extra_state()}

    def load_state_dict(self, sd: dict) -> None:
        self.model.load_state_dict(sd['model'])
        self.opt.load_state_dict(sd['optimizer'])
        self.stm.load_state_dict(numpy_tree(sd['stm']))
        self.pairs.load_state_dict(numpy_tree(sd['pairs']))
        self.recent.clear()
        self.recent.extend(tuple(MemFrame.from_state(f) for f in p) for p in sd['recent'])
        self.env, self.frames_seen, self.steps = sd['env'], sd['frames_seen'], sd['steps']
        self.load_extra_state(sd['extra'])

    def extra_state(self) -> dict:
        return {}

    def load_extra_state(self, sd: dict) -> None:
        pass


def numpy_tree(obj):
    """Checkpoints hold tensors (utils.io, for torch.load(weights_only=True)); memories want numpy."""
    if isinstance(obj, dict):
        return {k: numpy_tree(v) for k, v in obj.items()}
    return obj.numpy() if hasattr(obj, 'numpy') else obj

