"""Mining fidelity through OCLPlace's own path: how many distinct frames an anchor's K negatives are.

A stream of 600 frames drives a 300 m loop twice (1 m apart, lateral offset 0-2 m on the second lap), with
sparse random BEV images, into OCLPlace at M = 500, K = 3: insertion, forgetting passes, the LTM, refreshing
and one optimiser step per 4 frames (as configs/quick.yaml) of a small network (rotations 2, width 8: the counts measure the memories,
not the network). Then replay batches of the final memory are drawn until 200 anchors are collected, and for
each anchor we count the distinct frames (frame ids) among its valid negatives, whether a frame repeats, and
whether its positive is a copy of the anchor. Sec. IV-C.2 selects "the K closest" valid candidates: the
target is K distinct negatives for every anchor that has K distinct valid frames (all of them here).

    python bench.py --only negatives
"""
from __future__ import annotations

import numpy as np
import torch

from datasets.stream import Frame
from methods.oclplace import OCLPlace
from models.bevplace import BEVPlace
from utils.config import load_config
from utils.runtime import stream_blas_limits
from utils.seed import seed_everything

SIZE, N_FRAMES, LOOP_M, ANCHORS = 33, 600, 300.0, 200


def loop_stream(rng: np.random.Generator) -> list[Frame]:
    """N_FRAMES frames 1 m apart around a LOOP_M circle, driven twice; the second lap 0-2 m to the side."""
    s = np.arange(N_FRAMES, dtype=np.float64)
    radius = LOOP_M / (2 * np.pi) + np.where(s >= LOOP_M, rng.uniform(0, 2, N_FRAMES), 0.0)
    angle = 2 * np.pi * s / LOOP_M
    pos = np.stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(N_FRAMES)], 1)
    img = (rng.random((N_FRAMES, SIZE, SIZE)) < 0.15) * rng.integers(20, 256, (N_FRAMES, SIZE, SIZE))
    return [Frame(index=i, image=img[i].astype(np.uint8), position=pos[i], time=0.5 * i, env=1)
            for i in range(N_FRAMES)]


def measure(seed: int) -> dict:
    cfg = load_config(None, ['memory.size=500', 'memory.negatives=3', 'progress=false', 'ocl.batch_size=8',
                             'ocl.stream_batch=4'])
    rng = seed_everything(seed)
    model = BEVPlace(rotations=2, width=8, num_clusters=4, generator=torch.Generator().manual_seed(seed))
    method = OCLPlace(model, cfg, (SIZE, SIZE), torch.device('cpu'), rng)
    method.begin_env(1)
    with stream_blas_limits():
        frames = loop_stream(rng)
        for i in range(0, len(frames), cfg['ocl']['stream_batch']):
            method.observe(frames[i:i + cfg['ocl']['stream_batch']])
        distinct, repeat, self_positive, anchors = [], 0, 0, 0
        while anchors < ANCHORS:
            batch = method.make_batch()
            fid = batch.items.frame_id
            for a, p, negs, ok in zip(batch.anchor, batch.positive, batch.negatives, batch.valid):
                frames = fid[negs[ok]].tolist()
                distinct.append(len(set(frames)))
                repeat += len(set(frames)) < len(frames)
                self_positive += fid[p] == fid[a]
            anchors += len(batch)
    ltm_fid = method.ltm.items.frame_id
    return {'seed': seed, 'anchors': anchors, 'k': cfg['memory']['negatives'],
            'distinct_negatives_mean': float(np.mean(distinct)), 'anchors_with_a_repeated_negative': int(repeat),
            'positives_that_copy_the_anchor': int(self_positive), 'stm_items': len(method.stm),
            'stm_distinct_frames': int(len(np.unique(method.stm.items.frame_id))),
            'ltm_items_copied_from_stm': float(np.isin(ltm_fid, method.stm.items.frame_id).mean())
            if len(ltm_fid) else 0.0, 'mechanisms': dict(method.counters)}


def run(quick: bool = False) -> dict:
    rows = [measure(seed) for seed in range(1 if quick else 3)]
    return {'rows': rows, 'targets': {'k_distinct_negatives': all(
        r['distinct_negatives_mean'] == r['k'] and r['positives_that_copy_the_anchor'] == 0 for r in rows)}}
