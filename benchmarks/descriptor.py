"""Descriptor throughput of BEVPlace++ (models/bevplace.py) against a faithful copy of the official forward.

The official forward is the test reference `tests.reference_bevplace.official_forward` (a Python loop over the
rotations, the dense 201 x 201 `out2` always computed, NetVLAD residuals accumulated in a loop over clusters).
It runs on the same module, so both forwards share weights; their global descriptors must agree to 1e-4.

Measured: images/s at batch 1 and 32 (eval mode, no grad) for the paper preset (201 x 201, 8 rotations) and
the CPU preset (65 x 65, 4 rotations): fp32 and channels_last, and on CUDA TF32, bf16 autocast and bf16 with
channels_last; on a CPU with bf16 instructions (AVX512_BF16 or AMX) also bf16 with channels_last, the
`precision: bf16` a user of such a CPU may choose. The forwards are timed in turn within each repeat and
reported as min and median, with per-repeat speed-up ratios, so that a busy machine cannot fake a speed-up.

    python -c "import benchmarks.descriptor as b; print(b.run(quick=True))"
"""
from __future__ import annotations

import copy
import statistics
import time
from pathlib import Path

import torch

from models.bevplace import PRESETS, BEVPlace
from tests.reference_bevplace import official_forward

IMAGE_SIZE = {'paper': 201, 'cpu': 65}


def _sync(device: torch.device) -> None:
    if device.type == 'cuda':
        torch.cuda.synchronize()


@torch.no_grad()
def _images_per_s(fn, x: torch.Tensor, iters: int, warmup: bool = True) -> float:
    if warmup:  # allocator, oneDNN / cuDNN algorithm choice for this shape
        fn(x)
    _sync(x.device)
    t0 = time.perf_counter()
    for _ in range(iters):
        fn(x)
    _sync(x.device)
    return round(iters * x.shape[0] / (time.perf_counter() - t0), 2)


def _plan(preset: str, cpu: bool, quick: bool) -> list[tuple[int, int]]:
    """(batch, timed iterations) per measurement. The paper net costs ~11 GMAC per image (8 rotations), about
    0.3 s per image on 2 CPU cores, so quick CPU runs time it at batch 4 instead of 32."""
    if cpu and preset == 'paper':
        return [(1, 1), (4, 1)] if quick else [(1, 5), (32, 2)]
    if cpu:
        return [(1, 5), (32, 2)] if quick else [(1, 50), (32, 10)]
    return [(1, 10), (32, 3)] if quick else [(1, 100), (32, 20)]


def _interleaved(fns: dict, x: torch.Tensor, iters: int, repeats: int) -> dict:
    """images/s of each forward in `fns` (name -> (fn, input)), timed in turn within every repeat, so that a
    busy machine slows all of them alike; min and median over the repeats, and per-repeat ratios against
    'official' (its min and median). A single timing per forward gave a 7.7x "speed-up" of noise on a busy
    2-core machine."""
    times = {name: [] for name in fns}
    for name, (fn, inp) in fns.items():  # warm-up: allocator, oneDNN / cuDNN algorithm choice for this shape
        with torch.no_grad():
            fn(inp)
    for _ in range(repeats):
        for name, (fn, inp) in fns.items():
            times[name].append(_images_per_s(fn, inp, iters, warmup=False))
    out = {}
    for name, rates in times.items():
        out[f'{name}_img_s_min'], out[f'{name}_img_s_median'] = min(rates), float(statistics.median(rates))
        if name != 'official':
            ratios = [r / o for r, o in zip(rates, times['official'])]
            out[f'{name}_speedup_min'] = round(min(ratios), 2)
            out[f'{name}_speedup_median'] = round(float(statistics.median(ratios)), 2)
    return out


def cpu_has_bf16() -> bool:
    """Whether this CPU has bf16 instructions (the avx512_bf16 or amx_bf16 flag of /proc/cpuinfo, so Linux
    only) for oneDNN. torch's own mkldnn check also says yes on AVX-512 CPUs without them (Skylake to Ice
    Lake), where bf16 is emulated and slower than fp32; the benchmarks leave it out there."""
    try:
        flags = Path('/proc/cpuinfo').read_text().split()
    except OSError:
        return False
    return torch.backends.mkldnn.is_available() and bool({'avx512_bf16', 'amx_bf16'} & set(flags))


def _autocast(device: torch.device, fn):
    """fn under bf16 autocast (the descriptors come back as float32 for comparison)."""
    def run_bf16(t):
        with torch.autocast(device.type, dtype=torch.bfloat16):
            return fn(t).float()
    return run_bf16


def _tf32(fn):
    """fn with TF32 matrix multiplies and convolutions (CUDA), the global flags restored afterwards."""
    def run_tf32(t):
        old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
        try:
            return fn(t)
        finally:
            torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old
    return run_tf32


def run(quick: bool = False) -> dict:
    """Per preset and batch size: images/s of the fast forward (fp32, channels_last; on CUDA also TF32 and
    bf16; on CUDA and on a CPU with bf16 instructions bf16 + channels_last) against the official forward,
    interleaved over repeats (min and median), and the descriptors' max |diff| (fp32) and min cosine (bf16 +
    channels_last) against the fast fp32 forward."""
    device = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    cpu = device.type == 'cpu'
    bf16 = not cpu or cpu_has_bf16()
    repeats = 3 if quick or cpu else 5
    gen = torch.Generator().manual_seed(0)
    results = {'device': 'cpu' if cpu else torch.cuda.get_device_name(0), 'torch_threads': torch.get_num_threads(),
               'repeats': repeats, 'presets': {}}
    for name, preset in PRESETS.items():
        model = BEVPlace(**preset, generator=gen).to(device).eval()
        model_cl = copy.deepcopy(model).to(memory_format=torch.channels_last)
        size = IMAGE_SIZE[name]
        entry = {'image': size, **preset, 'descriptor_dim': model.descriptor_dim}
        for batch, iters in _plan(name, cpu, quick):
            x = torch.rand(batch, 3, size, size, generator=gen).to(device)
            x_cl = x.contiguous(memory_format=torch.channels_last)
            fns = {'fast': (model, x), 'official': (lambda t: official_forward(model, t)[2], x),
                   'fast_channels_last': (model_cl, x_cl)}
            if not cpu:
                fns.update({'fast_tf32': (_tf32(model), x), 'fast_bf16': (_autocast(device, model), x)})
            if bf16:
                fns['fast_bf16_channels_last'] = (_autocast(device, model_cl), x_cl)
            with torch.no_grad():
                desc = model(x)
                row = {'iters': iters, 'max_abs_diff': float((desc - official_forward(model, x)[2]).abs().max()),
                       'channels_last_max_abs_diff': float((model_cl(x_cl) - desc).abs().max())}
                if bf16:
                    low = _autocast(device, model_cl)(x_cl)
                    row['bf16_min_cosine'] = float(torch.nn.functional.cosine_similarity(low, desc, dim=1).min())
                if not cpu:
                    row['tf32_max_abs_diff'] = float((_tf32(model)(x) - desc).abs().max())
            row.update(_interleaved(fns, x, iters, repeats))
            entry[f'batch_{batch}'] = row
        results['presets'][name] = entry
    diffs = [r[d] for p in results['presets'].values() for k, r in p.items() if k.startswith('batch_')
             for d in ('max_abs_diff', 'channels_last_max_abs_diff')]
    results['max_abs_diff'] = max(diffs)
    results['within_1e-4'] = results['max_abs_diff'] <= 1e-4
    if bf16:
        cosines = [r['bf16_min_cosine'] for p in results['presets'].values() for k, r in p.items()
                   if k.startswith('batch_')]
        results['bf16_cosine_ge_0.999'] = min(cosines) >= 0.999
    if not cpu:
        paper32 = results['presets']['paper'].get('batch_32', {})
        results['paper_bf16_batch32_ge_2000_img_s'] = paper32.get('fast_bf16_img_s_median', 0) >= 2000
    return results
