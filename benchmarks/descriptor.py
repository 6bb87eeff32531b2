"""Descriptor throughput of BEVPlace++ (models/bevplace.py) against a faithful copy of the official forward.

The official forward is the test reference `tests.reference_bevplace.official_forward` (a Python loop over the
rotations, the dense 201 x 201 `out2` always computed, NetVLAD residuals accumulated in a loop over clusters).
It runs on the same module, so both forwards share weights; their global descriptors must agree to 1e-4.

Measured: images/s at batch 1 and 32 (fp32, eval mode, no grad) for the paper preset (201 x 201, 8 rotations)
and the CPU preset (65 x 65, 4 rotations); channels_last for the fast model, and on CUDA bf16 autocast too.

    python -c "import benchmarks.descriptor as b; print(b.run(quick=True))"
"""
from __future__ import annotations

import time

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


def run(quick: bool = False) -> dict:
    """images/s of fast vs official forward per preset and batch size, speedup and max |descriptor diff|."""
    device = torch.device('cuda' if torch.cuda.is_available() else 'cpu')
    cpu = device.type == 'cpu'
    gen = torch.Generator().manual_seed(0)
    results = {'device': 'cpu' if cpu else torch.cuda.get_device_name(0), 'torch_threads': torch.get_num_threads(),
               'presets': {}}
    for name, preset in PRESETS.items():
        model = BEVPlace(**preset, generator=gen).to(device).eval()
        size = IMAGE_SIZE[name]
        entry = {'image': size, **preset, 'descriptor_dim': model.descriptor_dim}
        for batch, iters in _plan(name, cpu, quick):
            x = torch.rand(batch, 3, size, size, generator=gen).to(device)
            with torch.no_grad():  # also the warm-up of both fp32 forwards at this shape
                desc = model(x)
                diff = float((desc - official_forward(model, x)[2]).abs().max())
            fast = _images_per_s(model, x, iters, warmup=False)
            official = _images_per_s(lambda t: official_forward(model, t)[2], x, iters, warmup=False)
            row = {'fast_img_s': fast, 'official_img_s': official, 'speedup': round(fast / official, 2),
                   'max_abs_diff': diff, 'iters': iters}
            if not cpu:
                with torch.autocast('cuda', dtype=torch.bfloat16):
                    row['fast_bf16_img_s'] = _images_per_s(model, x, iters)
                    with torch.no_grad():
                        row['bf16_max_abs_diff'] = float((model(x).float() - desc).abs().max())
            # channels_last (NHWC) also on CPU: oneDNN convolutions then skip the NCHW reorders
            model.to(memory_format=torch.channels_last)
            x_cl = x.contiguous(memory_format=torch.channels_last)
            row['fast_channels_last_img_s'] = _images_per_s(model, x_cl, iters)
            row['channels_last_speedup'] = round(row['fast_channels_last_img_s'] / official, 2)
            with torch.no_grad():
                row['channels_last_max_abs_diff'] = float((model(x_cl) - desc).abs().max())
            if not cpu:
                with torch.autocast('cuda', dtype=torch.bfloat16):
                    row['fast_bf16_channels_last_img_s'] = _images_per_s(model, x_cl, iters)
            model.to(memory_format=torch.contiguous_format)
            entry[f'batch_{batch}'] = row
        results['presets'][name] = entry
    diffs = [r[d] for p in results['presets'].values() for k, r in p.items() if k.startswith('batch_')
             for d in ('max_abs_diff', 'channels_last_max_abs_diff')]
    results['max_abs_diff'] = max(diffs)
    results['within_1e-4'] = results['max_abs_diff'] <= 1e-4
    return results
