"""Loop-detector benchmark (issue targets: query latency BEV + descriptor + search p95 <= 50 ms with 5 000
frames in the database at the CPU preset; how far background learning falls behind a 10 Hz stream).

`run()` builds a LoopDetector with the CPU-preset network (configs/cpu.yaml; untrained weights: the latency
does not depend on them), fills its database with 5 000 frames (random unit descriptors, stamps 0.1 s apart),
then times `add` on HDL-64E-like scans (tests/scans.py) a quarter of the native azimuth resolution, as the CPU
preset's synthetic sensors (30 000 points): per stage p50 / p95, verification off (the
query stages do not use it; it is timed in the demo). Then the same network learns with OCLPlace in the
background while scans arrive at 10 Hz: frames queued, seconds behind, frames skipped, learning time per scan;
on CPU, and also on the GPU when there is one (`lag_cuda`; `targets.cuda_keeps_up_10hz`: no scan skipped,
i.e. learning keeps up with the stream).
"""
from __future__ import annotations

import time

import numpy as np
import torch

from loop_closure import LoopDetector
from models.bevplace import build_model
from tests.scans import hdl64_like_scan
from utils.config import load_config
from utils.runtime import stream_blas_limits

DATABASE = 5000
SCAN_POINTS = 30_000


def _detector(overrides: list[str], device: str = 'cpu') -> LoopDetector:
    cfg = load_config(['configs/cpu.yaml'], ['progress=false', f'device={device}', *overrides])
    return LoopDetector(cfg, build_model(cfg['model']).state_dict())


def query_latency(queries: int, rng: np.random.Generator) -> dict:
    det = _detector(['loop_closure.learning=frozen', 'loop_closure.verify.enabled=false',
                     'loop_closure.exclusion_s=30.0'])
    z = rng.standard_normal((DATABASE, det.db.desc.shape[1])).astype(np.float32)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    image = np.zeros(det.db.images.shape[1:], np.uint8)
    for i in range(DATABASE):
        det.db.append(z[i], image, 0.1 * i, np.eye(4), np.zeros((0, 3), np.float32))
    scans = [hdl64_like_scan(SCAN_POINTS, rng) for _ in range(4)]
    for k in range(queries + 3):
        if k == 3:
            det.timings.clear()  # 3 warm-up queries
        det.add(scans[k % 4], 0.1 * (DATABASE + k), np.eye(4))
    lat = det.latency()
    keep = ('bev', 'descriptor', 'search', 'query')
    return {'database_frames': DATABASE, 'scan_points': SCAN_POINTS, 'queries': queries,
            **{f'{s}_{q}': lat[s][q] for s in keep for q in ('p50_ms', 'p95_ms')},
            'targets': {'query_p95_le_50ms': lat['query']['p95_ms'] <= 50.0}}


def learning_lag(frames: int, rng: np.random.Generator, hz: float = 10.0, device: str = 'cpu') -> dict:
    """Scans 2 m apart along a line at `hz`, background OCLPlace learning on `device`, verification off."""
    det = _detector(['loop_closure.learning=background', 'loop_closure.verify.enabled=false'], device)
    scans = [hdl64_like_scan(SCAN_POINTS, rng) for _ in range(8)]
    t0 = time.perf_counter()
    for i in range(frames):
        pose = np.eye(4)
        pose[0, 3] = 2.0 * i
        time.sleep(max(0.0, t0 + i / hz - time.perf_counter()))
        det.add(scans[i % 8], i / hz, pose)
    end = time.perf_counter()
    det.drain()  # the catch-up: the frames queued at the last scan (close then also ends the session)
    lag = det.lag()
    lag['catch_up_s'] = time.perf_counter() - end
    det.close()
    lag['stream_hz'], lag['frames'], lag['device'] = hz, frames, device
    return lag


def run(quick: bool = False) -> dict:
    """Torch on one thread: on 2 cores the query and the background learner each get one (two threads each
    oversubscribe the cores and spin)."""
    rng = np.random.default_rng(0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with stream_blas_limits():
            out = {'threads': 1, 'query': query_latency(50 if quick else 300, rng),
                   'lag_cpu': learning_lag(50 if quick else 200, rng)}
            if torch.cuda.is_available():
                out['lag_cuda'] = lag = learning_lag(50 if quick else 200, rng, device='cuda')
                out['targets'] = {'cuda_keeps_up_10hz': lag['skipped'] == 0}
            return out
    finally:
        torch.set_num_threads(threads)
