"""Speed and peak memory of metrics.evaluate_sequence on KITTI-00-sized streams (OCLPlace Sec. V-E).

Targets: N = 4 541 frames (KITTI 00) of 8192-D descriptors in <= 5 s on 2 CPU cores, and N = 30 000
within a 4 GiB peak. Each size runs in a fresh subprocess with BLAS limited to `threads` threads, so
its peak RSS (resource.getrusage ru_maxrss, inputs included) belongs to that size alone; the
tracemalloc peak is the numpy working memory of evaluate_sequence on top of its inputs.
Descriptors are random unit vectors (the cost does not depend on their content), so the F1 printed
alongside is meaningless; the trajectory is a car circling a block at 10 Hz, which gives later laps
real revisits.

    python -m benchmarks.eval_bench [--quick] [--json PATH]     or     python benchmarks/eval_bench.py ...
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as `python benchmarks/eval_bench.py`: put the repo root on the path
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import metrics  # noqa: E402

DIM = 8192  # BEVPlace++ NetVLAD descriptor size
PROTOCOL = {"revisit_radius_m": 10.0, "fp_radius_m": 20.0, "exclusion_s": 30.0}  # InCloud-style
TIME_TARGET = {"n": 4541, "seconds": 5.0}
MEMORY_TARGET = {"n": 30000, "gib": 4.0}
GIB = 1024 ** 3


def synthetic_stream(n: int, dim: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(desc (n, dim) float32 unit rows, positions (n, 3) m, times (n,) s) of a car lapping a block.

    The block is 200 m x 150 m (one lap = 700 m, first revisit after about 900 frames); the speed
    swings between 2 and 14 m/s over 45 s (about 0.8 m per frame at 10 Hz, as in KITTI), with 0.3 m
    of lateral GPS-like noise.
    """
    times = np.arange(n) * 0.1
    speed = 8.0 + 6.0 * np.sin(2 * np.pi * times / 45.0)  # m/s
    s = np.cumsum(speed * 0.1) % 700.0  # arc length along the lap, m
    corners = [0.0, 200.0, 350.0, 550.0, 700.0]
    x = np.interp(s, corners, [0.0, 200.0, 200.0, 0.0, 0.0])
    y = np.interp(s, corners, [0.0, 0.0, 150.0, 150.0, 0.0])
    positions = np.c_[x, y, 0.5 * np.sin(s / 100.0)] + rng.normal(0.0, 0.3, (n, 3)) * [1, 1, 0]
    desc = rng.standard_normal((n, dim), dtype=np.float32)  # float32 directly: no (n, dim) float64
    for a in range(0, n, 4096):  # normalise in blocks, again to avoid a full-size temporary
        block = desc[a:a + 4096]
        block /= np.sqrt(np.einsum("ij,ij->i", block, block))[:, None]
    return desc, positions, times


def _measure_in_this_process(n: int, dim: int, seed: int) -> dict:
    desc, positions, times = synthetic_stream(n, dim, np.random.default_rng(seed))
    tracemalloc.start()
    start = time.perf_counter()
    result = metrics.evaluate_sequence(desc, positions, times, **PROTOCOL)
    seconds = time.perf_counter() - start
    traced_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return {"n": n, "dim": dim, "seconds": seconds,
            "peak_rss_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GIB,  # KiB on Linux
            "traced_peak_gib": traced_peak / GIB, "inputs_gib": (desc.nbytes + positions.nbytes) / GIB,
            "n_queries": result["n_queries"], "n_revisits": result["n_revisits"], "max_f1": result["max_f1"]}


def measure(n: int, dim: int = DIM, threads: int = 2, seed: int = 0) -> dict:
    """One row of the table, measured in a fresh interpreter with `threads` BLAS/OpenMP threads."""
    env = dict(os.environ, **{var: str(threads)
                              for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")})
    cmd = [sys.executable, str(Path(__file__).resolve()),
           "--child", str(n), "--dim", str(dim), "--seed", str(seed)]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return {**json.loads(out.splitlines()[-1]), "threads": threads}


def run(quick: bool = False) -> dict:
    """Scaling table over N (1k, 4 541, 10k, 30k; quick: 1k and 4 541 only) and both target checks.

    The memory check is None when N = 30 000 was not run (quick).
    """
    sizes = (1000, TIME_TARGET["n"]) if quick else (1000, TIME_TARGET["n"], 10000, MEMORY_TARGET["n"])
    rows = [measure(n) for n in sizes]
    by_n = {r["n"]: r for r in rows}
    seconds = by_n[TIME_TARGET["n"]]["seconds"]
    peak = by_n[MEMORY_TARGET["n"]]["peak_rss_gib"] if MEMORY_TARGET["n"] in by_n else None
    return {"protocol": PROTOCOL, "dim": DIM, "rows": rows,
            "time_target": {**TIME_TARGET, "measured_s": seconds, "ok": seconds <= TIME_TARGET["seconds"]},
            "memory_target": {**MEMORY_TARGET, "measured_gib": peak,
                              "ok": None if peak is None else peak <= MEMORY_TARGET["gib"]}}


def _markdown(report: dict) -> str:
    lines = ["| N | threads | seconds | peak RSS (GiB) | traced peak (GiB) | inputs (GiB) | revisits |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {r['n']} | {r['threads']} | {r['seconds']:.2f} | {r['peak_rss_gib']:.2f} | "
              f"{r['traced_peak_gib']:.3f} | {r['inputs_gib']:.2f} | {r['n_revisits']} |"
              for r in report["rows"]]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only N = 1 000 and 4 541 (a few seconds)")
    parser.add_argument("--json", type=Path, help="also write the report to this JSON file")
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)  # internal: measure one N here
    parser.add_argument("--dim", type=int, default=DIM, help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(_measure_in_this_process(args.child, args.dim, args.seed)))
        return
    report = run(quick=args.quick)
    print(_markdown(report))
    print(json.dumps({k: report[k] for k in ("time_target", "memory_target")}))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
