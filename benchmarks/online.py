"""Online-step benchmark (issue targets: memory work <= 10 % of an OCLPlace step; >= 10 scans/s on a GPU).

`run()` builds OCLPlace at the paper's memory settings (M = 1000, K = 3) for each network preset (paper:
201x201, 8 rotations, 8192-D; cpu: configs/cpu.yaml), fills the STM and the LTM with synthetic BEV-like
frames, then times online steps split into embedding the new frame, training (loss, backward, Adam step) and
memory work: insertion, mining, one forgetting pass (Alg. 1, median of 3) amortised over
methods.oclplace.forget_every frames, feature refreshing amortised over memory.refresh_every frames, and the
end-of-environment LTM consolidation amortised over a 1000-frame environment. Throughput (scans/s) and the
real-time factor against a 10 Hz LiDAR follow from the per-frame total. `scaling_M` repeats the CPU-preset measurement for M = 100, 200,
500 and 1000. On a CPU with native bf16 (AVX512_BF16 or AMX) one more CPU-preset row runs with
`precision=bf16`.
"""
from __future__ import annotations

import copy
import time

import numpy as np
import torch

from benchmarks.descriptor import cpu_has_bf16
from datasets.stream import Frame
from memory.items import Items
from methods.oclplace import OCLPlace
from models.bevplace import build_model
from utils.config import load_config
from utils.runtime import stream_blas_limits
from utils.seed import seed_everything

PRESETS = {'paper': [], 'cpu': ['configs/cpu.yaml']}
FRAMES_PER_ENV = 1000  # consolidation is amortised over an environment of this many frames


def _frames(n: int, size: int, rng: np.random.Generator, env: int = 1) -> list[Frame]:
    """A loop of n frames 2 m apart with sparse random BEV images (about 15 % occupied pixels)."""
    angle = np.arange(n) * 2.0 / 150.0
    pos = np.stack([150 * np.cos(angle), 150 * np.sin(angle), np.zeros(n)], 1)
    img = (rng.random((n, size, size)) < 0.15) * rng.integers(20, 256, (n, size, size))
    return [Frame(index=i, image=img[i].astype(np.uint8), position=pos[i], time=0.25 * i, env=env)
            for i in range(n)]


def _timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def measure(preset: str, steps: int, device: torch.device, memory_size: int = 1000,
            forget_repeats: int = 3, precision: str = 'fp32') -> dict:
    if forget_repeats < 1:
        raise ValueError(f'bench online: forget_repeats must be >= 1, got {forget_repeats}')
    with stream_blas_limits():  # as in run_ocl.py's stream
        return _measure(preset, steps, device, memory_size, forget_repeats, precision)


def _measure(preset: str, steps: int, device: torch.device, memory_size: int, forget_repeats: int,
             precision: str) -> dict:
    cfg = load_config(PRESETS[preset], [f'memory.size={memory_size}', f'precision={precision}', 'progress=false'])
    rng = seed_everything(0)
    size = 2 * round(cfg['bev']['range_m'] / cfg['bev']['pixel_m']) + 1
    model = build_model(cfg['model']).to(device)
    if cfg['channels_last']:  # as run_ocl.py: NHWC weights beside the NHWC inputs
        model.to(memory_format=torch.channels_last)
    method = OCLPlace(model, cfg, (size, size), device, rng)
    method.begin_env(1)
    # Fill the STM (M/2 pairs) and the LTM without training: descriptors are random unit vectors.
    fill = _frames(cfg['memory']['size'] + 2, size, rng)
    dim = method.dim

    z = rng.standard_normal((len(fill), dim)).astype(np.float32)
    items = Items.of_frames(fill, z / np.linalg.norm(z, axis=1, keepdims=True), first_id=0)
    items.partner = np.arange(len(fill)) ^ 1
    for p in range(len(fill) // 2):
        method.stm.add_pair(items.take([2 * p, 2 * p + 1]))
    method.frames_seen = len(fill)  # the streamed frames below get new frame ids
    # The pass changes the STM and the LTM, so each repeat runs on a copy of the filled memory (its rng
    # included: the final pass on `method` makes the same decisions); the median is robust to one slow pass.
    forget_s = float(np.median([_timed(copy.deepcopy(method).forget_and_consolidate)
                                for _ in range(forget_repeats)]))
    method.forget_and_consolidate()
    ltm_n = len(method.ltm)

    new = _frames(steps + 1, size, rng)
    method.observe([new[0]])  # warm-up (allocations, first-call overheads)
    method.timers = dict.fromkeys(method.timers, 0.0)
    for f in new[1:]:
        method.observe([f])
    per = {k: v / steps for k, v in method.timers.items()}
    # Refresh and consolidation embed in batches: time a 64-image batch and scale to the memory sizes.
    probe = method.stm.items.images[:64]
    per_image = _timed(lambda: method.embed(probe)) / len(probe)
    refresh_s = per_image * len(method.stm)        # every stored STM image
    consolidate_s = per_image * 3 * ltm_n          # the LTM's 3 images per triplet
    memory = (per['memory'] + per['mining'] + forget_s / cfg['methods']['oclplace']['forget_every']
              + refresh_s / cfg['memory']['refresh_every'] + consolidate_s / FRAMES_PER_ENV)
    total = per['embed'] + per['train'] + memory
    return {'preset': preset, 'device': str(device), 'precision': precision, 'M': cfg['memory']['size'], 'D': dim, 'K': cfg['memory']['negatives'],
            'batch_size': cfg['ocl']['batch_size'], 'steps_timed': steps, 'forget_repeats': forget_repeats,
            'ltm_triplets': ltm_n,
            'ms_embed': 1e3 * per['embed'], 'ms_train': 1e3 * per['train'],
            'ms_memory': 1e3 * memory, 'ms_forgetting_pass': 1e3 * forget_s,
            'ms_insert_and_mining': 1e3 * (per['memory'] + per['mining']),
            'ms_refresh_pass': 1e3 * refresh_s, 'ms_consolidation_pass': 1e3 * consolidate_s,
            'memory_share': memory / total, 'scans_per_s': 1.0 / total, 'realtime_factor_10hz': 0.1 / total,
            'targets': {'memory_share_le_0.10': memory / total <= 0.10}}


def run(quick: bool = False) -> dict:
    devices = [torch.device('cpu')] + ([torch.device('cuda')] if torch.cuda.is_available() else [])
    rows = []
    for device in devices:
        for preset in PRESETS:
            steps = (1 if quick else 3) if (preset == 'paper' and device.type == 'cpu') else (5 if quick else 20)
            rows.append(measure(preset, steps, device))
    # how the memory work grows with M (CPU preset on CPU): forgetting pass, per-step insertion + mining;
    # M = 1000 is the CPU-preset row above, measured with the same number of steps
    cpu_row = next(r for r in rows if r['preset'] == 'cpu' and r['device'] == 'cpu')
    # bf16 autocast on a CPU that runs it natively (benchmarks.descriptor.cpu_has_bf16): the CPU preset's
    # step with `precision=bf16`, the same steps as its fp32 row
    if cpu_has_bf16():
        rows.append(measure('cpu', cpu_row['steps_timed'], torch.device('cpu'), precision='bf16'))
    scaling = [measure('cpu', cpu_row['steps_timed'], torch.device('cpu'), memory_size=m)
               for m in (100, 200, 500)] + [cpu_row]
    keys = ('M', 'ms_forgetting_pass', 'ms_insert_and_mining', 'ms_memory', 'ms_train', 'memory_share')
    return {'rows': rows, 'scaling_M': [{k: r[k] for k in keys} for r in scaling]}
