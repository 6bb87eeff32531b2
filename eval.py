"""Loop-closure evaluation of one checkpoint on the test sequences of every environment.

Protocol (metrics.py): for each query, the top-1 match by L2 descriptor distance among frames older than
the environment's exclusion window (eval.exclusion_s); a query is a revisit when a searchable frame lies
within eval.revisit_radius_m (and is left out when fewer than eval.min_support do); accepted matches within
that radius are true positives, others false positives (grey zone up to eval.fp_radius_m, when set, is not
counted); max F1 over an exact sweep of every distinct top-1 distance. An environment's score is the mean
over its test sequences.

    python eval.py --checkpoint runs/demo/oclplace/checkpoints/env5.pth   # on the protocol the run used
    python eval.py --checkpoint runs/pretrain/model.pth synthetic.order=[roads]   # ... with an override
    python eval.py --checkpoint model_best.pth.tar protocol=real real.data_root=/data   # official (paper network)
    python eval.py --scan-context configs/cpu.yaml          # the training-free Scan Context reference row

A checkpoint of this repository stores its config: it is evaluated with the network, images, protocol and
world it was trained for (the rest of the stored config, such as its method, is the writing run's and is left
out), and config files and key=value given here change that config (never the network or the images).
Official checkpoints store none: default.yaml plus the files and overrides given. The results JSON goes next
to the checkpoint (<name>_eval.json) unless --out says otherwise.

--scan-context scores Scan Context (models/scan_context.py, settings methods.scan_context) instead of a network,
by the same rules and on the same frames, on the protocol of default.yaml plus the files and overrides given;
its descriptors are cached under cache_dir, and the JSON is written only with --out.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import metrics
from datasets.protocol import load_environments, load_scan_contexts
from models.bevplace import build_model, load_weights, set_precision
from utils.config import checkpoint_config, load_config, split_args
from utils.io import atomic_write_json, check_out_file, git_revision, torch_load
from utils.runtime import resolve_device, script_main


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=' '.join(__doc__.split('\n\n')[0].split()))  # the first paragraph
    p.add_argument('args', nargs='*', metavar='CONFIG.yaml | key=value',
                   help='delta YAML files (applied in order on configs/default.yaml), then dotted overrides, '
                        'e.g. synthetic.order=[roads,city]')
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument('--checkpoint', help="this repo's .pth or the official model_best.pth.tar")
    what.add_argument('--scan-context', action='store_true',
                      help='evaluate the training-free Scan Context descriptor instead (no network)')
    p.add_argument('--out', default=None, help='results JSON (default: next to the checkpoint; --scan-context: none)')
    return p.parse_intermixed_args(argv)


def format_table(rows: list[dict]) -> str:
    lines = ['| environment | max F1 | bootstrap 95 % | R@1 |', '|---|---|---|---|']
    lines += [f'| {r["env"]} | {r["max_f1"]:.3f} | {r["max_f1_ci95"][0]:.3f}-{r["max_f1_ci95"][1]:.3f} | '
              f'{r["recall_at_1"]:.3f} |' for r in rows]
    mean = sum(r['max_f1'] for r in rows) / max(len(rows), 1)
    lines.append(f'| **mean** | **{mean:.3f}** | | |')
    return '\n'.join(lines)


def eval_config(ckpt: Path, trained: dict | None, files: list[str], overrides: list[str]) -> dict:
    """The config to evaluate with: the checkpoint's own (`trained`, utils.config.checkpoint_config: network and
    images stay the checkpoint's) or default.yaml, then files and overrides."""
    if not isinstance(trained, dict):
        return load_config(files, overrides)
    cfg = checkpoint_config(ckpt, trained, files, overrides)
    print(f'evaluating on the protocol stored in {ckpt.name}: {cfg["protocol"]} '
          f'({", ".join(cfg[cfg["protocol"]]["order"])}); config files and key=value given here override it')
    return cfg


def scan_context_main(files: list[str], overrides: list[str], out: str | None) -> None:
    cfg = load_config(files, overrides)
    rows = metrics.evaluate_scan_context(load_scan_contexts(cfg), cfg['methods']['scan_context']['num_candidates'])
    print(format_table(rows))
    if out:
        atomic_write_json(Path(out), {'method': 'scan_context', 'protocol': cfg['protocol'],
                                      'scan_context': cfg['methods']['scan_context'], 'git': git_revision(),
                                      'environments': rows})
        print(f'wrote {out}')


def main(argv=None) -> None:
    args = parse_args(argv)
    files, overrides = split_args(args.args)
    if args.out:
        check_out_file(args.out)
    if args.scan_context:
        scan_context_main(files, overrides, args.out)
        return
    ckpt = Path(args.checkpoint)
    stored = torch_load(ckpt)
    trained = stored.get('config') if isinstance(stored, dict) else None
    cfg = eval_config(ckpt, trained, files, overrides)
    device = resolve_device(cfg)
    model = build_model(cfg['model']).to(device)
    print(f'{ckpt}: {load_weights(model, ckpt)}')

    envs = load_environments(cfg)
    set_precision(cfg['precision'])
    rows = metrics.evaluate_environments(model, envs, device, cfg['ocl']['eval_batch'], cfg['progress'],
                                         precision=cfg['precision'], channels_last=cfg['channels_last'])
    print(format_table(rows))
    out = Path(args.out) if args.out else ckpt.with_name(ckpt.stem + '_eval.json')
    atomic_write_json(out, {'checkpoint': str(ckpt), 'protocol': cfg['protocol'], 'model': cfg['model'],
                            'git': git_revision(), 'environments': rows})
    print(f'wrote {out}')


if __name__ == '__main__':
    script_main(main)
