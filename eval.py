"""Loop-closure evaluation of one checkpoint on the test sequences of every environment.

Protocol (metrics.py): for each query, the top-1 match by L2 descriptor distance among frames older than
the environment's exclusion window (eval.exclusion_s); a query is a revisit when a searchable frame lies
within eval.revisit_radius_m; accepted matches within that radius are true positives, others false
positives (grey zone up to eval.fp_radius_m, when set, is not counted); max F1 over an exact sweep of every
distinct top-1 distance. An environment's score is the mean over its test sequences.

    python eval.py --checkpoint runs/pretrain/model.pth
    python eval.py configs/cpu.yaml --checkpoint runs/x/model.pth --out results/eval.json
    python eval.py --checkpoint model_best.pth.tar protocol=real real.data_root=/data   # official weights
"""
from __future__ import annotations

import argparse
from pathlib import Path

import metrics
from datasets.protocol import load_environments
from models.bevplace import build_model, load_weights
from utils.config import load_config, split_args
from utils.io import CheckpointError, atomic_write_json, git_revision, torch_load
from utils.runtime import resolve_device, script_main


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('args', nargs='*', metavar='CONFIG.yaml | key=value',
                   help='delta YAML files (applied in order on configs/default.yaml), then dotted overrides, e.g. synthetic.order=[roads,city]')
    p.add_argument('--checkpoint', required=True, help="this repo's .pth or the official model_best.pth.tar")
    p.add_argument('--out', default=None, help='results JSON (default: next to the checkpoint)')
    return p.parse_intermixed_args(argv)


def format_table(rows: list[dict]) -> str:
    lines = ['| environment | max F1 | R@1 |', '|---|---|---|']
    lines += [f'| {r["env"]} | {r["max_f1"]:.3f} | {r["recall_at_1"]:.3f} |' for r in rows]
    mean = sum(r['max_f1'] for r in rows) / max(len(rows), 1)
    lines.append(f'| **mean** | **{mean:.3f}** | |')
    return '\n'.join(lines)


def main(argv=None) -> None:
    args = parse_args(argv)
    files, overrides = split_args(args.args)
    cfg = load_config(files, overrides)
    ckpt = Path(args.checkpoint)
    # Our checkpoints carry their config: build the network they were trained with and make the images it
    # was trained on (global BEV geometry and each environment's kind, z crop and aggregation). Official
    # checkpoints are the paper network on the default geometry.
    stored = torch_load(ckpt)
    if isinstance(stored, dict) and isinstance(stored.get('config'), dict):
        trained = stored['config']
        if not all(isinstance(trained.get(k), dict) for k in ('model', 'bev')):
            raise CheckpointError(f'{ckpt}: its config is not a config of this repository (no model or bev block)')
        cfg['model'], cfg['bev'] = trained['model'], trained['bev']
        for name, env in cfg[cfg['protocol']]['environments'].items():
            old = trained.get(cfg['protocol'], {}).get('environments', {}).get(name)
            if old:
                env.update({k: old[k] for k in ('bev', 'z_range_m', 'aggregate') if k in old})
    device = resolve_device(cfg)
    model = build_model(cfg['model']).to(device)
    print(f'{ckpt}: {load_weights(model, ckpt)}')

    envs = load_environments(cfg)
    rows = metrics.evaluate_environments(model, envs, device, cfg['ocl']['eval_batch'], cfg['progress'])
    print(format_table(rows))
    out = Path(args.out) if args.out else ckpt.with_name(ckpt.stem + '_eval.json')
    atomic_write_json(out, {'checkpoint': str(ckpt), 'protocol': cfg['protocol'], 'model': cfg['model'],
                            'git': git_revision(), 'environments': rows})
    print(f'wrote {out}')


if __name__ == '__main__':
    script_main(main)
