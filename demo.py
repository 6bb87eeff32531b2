"""`make demo`: the whole online protocol on the embedded synthetic world, on a 2-core CPU.

Generates the six-environment world (cached), pre-trains BEVPlace++ (CPU preset) on the first environment,
runs OCLPlace through the online protocol beside its two references (the training-free Scan Context and the
offline model unchanged), and prints their F1 rows, mF1 and forgetting side by side. The baselines take as
long as OCLPlace each on protocol v2 (5 483 stream frames); `make quick` runs them all.
Every run is a plain `run_ocl.py` call, so any row can be re-run or resumed by hand:

    python run_ocl.py --resume configs/demo.yaml method.name=oclplace run_dir=runs/demo/oclplace

It takes no arguments (`--help` describes it); a rerun skips the finished rows.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

METHODS = ['scan_context', 'source_only', 'oclplace']
CONFIG = 'configs/demo.yaml'
OUT = Path('runs/demo')


def main(argv: list[str] | None = None) -> None:
    argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    t0 = time.time()
    for name in METHODS:
        print(f'\n==== {name} ====', flush=True)
        cmd = [sys.executable, 'run_ocl.py', CONFIG, f'method.name={name}', f'run_dir={OUT / name}', '--resume']
        if subprocess.run(cmd).returncode != 0:
            sys.exit(f'error: run_ocl.py failed for {name} (log: {OUT / name / "log.txt"})')
    results = {m: json.loads((OUT / m / 'results.json').read_text()) for m in METHODS}
    envs = results[METHODS[0]]['envs']
    print('\nFinal max F1 per environment (after the last step), mF1 and forgetting F, in %:\n')
    print('| method | ' + ' | '.join(envs) + ' | mF1 | F |')
    print('|---' * (len(envs) + 3) + '|')
    for m, r in results.items():
        row = ' | '.join(f'{100 * v:.1f}' for v in r['f1'][-1])
        print(f'| {m} | {row} | {100 * r["mf1"]:.2f} | {100 * r["forgetting"]:.2f} |')
    print(f'\ndemo finished in {(time.time() - t0) / 60:.1f} min; runs in {OUT}/')


if __name__ == '__main__':
    main()
