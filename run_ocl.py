"""The online continual-learning protocol (paper Sec. V-D): offline model -> one environment after another.

For each environment after the first, its training sequence arrives as a stream (each scan once, in time
order, nothing from the future); the method observes stream batches and learns online. Before the first
stream and after each one, every environment's test sequences are evaluated, giving the F1 matrix
F1[i][j] (after step i, on environment j; row 0 = the offline model). Results: <run_dir>/results.json with
the matrix, mF1 (Eq. 21) and forgetting F (Eq. 22), then a `done` marker.

    python run_ocl.py                                        # paper settings, synthetic world, OCLPlace
    python run_ocl.py configs/cpu.yaml method.name=er        # CPU preset, experience replay
    python run_ocl.py configs/cpu.yaml --resume              # continue a killed run where it stopped
    python run_ocl.py protocol=real real.data_root=/data     # the paper's six datasets

The offline model is pretrain.checkpoint when set; otherwise train_offline.py runs once (same settings and
pretrain.seed) into <cache_dir>/pretrained/<hash>/ and every method and run seed with those settings reuses it.

    python run_ocl.py configs/cpu.yaml configs/table2/scan_context.yaml   # the training-free reference row

A reference row (method.name in methods.REFERENCE_ROWS: scan_context) needs neither the offline model nor the
stream: each environment is evaluated once and, since nothing learns, that row is every row of the matrix.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
import yaml
from tqdm import tqdm

import metrics
from datasets.protocol import (comparable_data, data_record, environment_names, load_environments,
                               load_scan_contexts, offline_model_settings, real_roots)
from datasets.stream import Stream
from methods import REFERENCE_ROWS, get_method
from models.bevplace import build_model, check_initial_weights, load_weights, set_precision
from utils.config import (ConfigError, config_hash, leaves, load_config, origin, run_settings, split_args,
                          stored_config)
from utils.io import CheckpointError, atomic_torch_save, atomic_write_json, git_revision, load_checkpoint, torch_load
from utils.locks import build_once
from utils.runtime import (die_with_parent, machine, resolve_device, script_main, start_run, stream_blas_limits,
                           usable_cores)
from utils.seed import rng_state, seed_everything, set_rng_state


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=' '.join(__doc__.split('\n\n')[0].split()))  # the first paragraph
    p.add_argument('args', nargs='*', metavar='CONFIG.yaml | key=value',
                   help='delta YAML files (applied in order on configs/default.yaml), then dotted overrides, '
                        'e.g. method.name=er memory.size=200 seed=1')
    p.add_argument('--resume', action='store_true', help='continue from <run_dir>/checkpoints/last.pth')
    return p.parse_intermixed_args(argv)


def pretrained_checkpoint(cfg: dict, files: list[str], overrides: list[str]) -> Path:
    """The offline model for this config: pretrain.checkpoint, or a shared one trained on first use."""
    if cfg['pretrain']['checkpoint']:
        return Path(cfg['pretrain']['checkpoint'])
    # The run seed is not part of the key: every seed of a setting starts from one offline model (pretrain.seed).
    # What changes the model's numbers is: the data (world settings and generator), the thread count, the memory
    # layout, the precision and the device.
    threads = cfg['pretrain']['num_threads'] or usable_cores()  # not the run's: sweep workers share it
    settings = offline_model_settings(cfg)
    settings['numerics'] = {'threads': threads, **settings['numerics']}
    key = config_hash(settings)
    out = Path(cfg['cache_dir']) / 'pretrained' / key

    def train() -> None:
        print(f'no offline model for these settings yet: running train_offline.py into {out}')
        try:  # a killed pre-training's checkpoint goes on (--resume below); a damaged one would fail every run
            if (out / 'checkpoint.pth').is_file():
                torch_load(out / 'checkpoint.pth')
        except CheckpointError as e:
            print(f'note: {e}; the offline training starts afresh')
            (out / 'checkpoint.pth').unlink()
        # --resume: a pre-training killed with its run (hours at paper scale) goes on from its last epoch
        cmd = [sys.executable, str(Path(__file__).with_name('train_offline.py')), '--resume', *files, *overrides,
               f'pretrain.run_dir={out}', f'progress={str(cfg["progress"]).lower()}', f'num_threads={threads}']
        if subprocess.run(cmd, preexec_fn=die_with_parent(os.getpid())).returncode != 0:
            raise SystemExit(f'error: offline training failed (log: {out / "log.txt"})')

    # concurrent runs of these settings (the methods of one seed) train it once
    build_once(Path(cfg['cache_dir']) / 'locks' / f'pretrained-{key}.lock', (out / 'done').is_file, train)
    return out / 'model.pth'


# Layout of the method state in checkpoints/*.pth. 2: memories as memory.items.Items with frame ids, and the
# mechanism counters. A checkpoint of another format cannot resume (its memories would not load).
CHECKPOINT_FORMAT = 2


# Keys a resumed or finished run may differ in: a moved run folder or cache rebuilds nothing that the numbers
# depend on (the caches' and the offline model's keys hold every setting that does), nor do threads or device
RUN_FREE_KEYS = ('progress', 'num_threads', 'device', 'run_dir', 'cache_dir')


def changed_settings(cfg: dict, stored: dict) -> list[str]:
    """The dotted keys of what the run reads (utils.config.run_settings; RUN_FREE_KEYS and pretrain.run_dir
    aside) in which cfg differs from a run's saved config, already read onto today's defaults
    (stored_config). A block only one side reads (another method's, another protocol's) shows as its
    method.name or protocol."""
    now, then = run_settings(cfg), run_settings(stored)
    return [k for k in sorted(set(now) & set(then)) if now[k] != then[k]
            and k.split('.')[0] not in RUN_FREE_KEYS and k != 'pretrain.run_dir']


def changes_text(keys: list[str], cfg: dict, stored: dict) -> str:
    """'key: old -> new; ...' for the first four keys."""
    now, then = leaves(cfg), leaves(stored)
    return '; '.join(f'{k}: {then.get(k)!r} -> {now.get(k)!r}' for k in keys[:4]) + ('; ...' if keys[4:] else '')


def check_finished(cfg: dict, origins: dict) -> None:
    """A finished run folder is left untouched. Given other values on the command line than it ran with (say
    seed=7 for a seed-6 folder), that is an error, lest the user believe they ran; values that differ because
    a file or a default changed since (a later commit) get a note, so that make demo still skips its
    finished runs."""
    saved = Path(cfg['run_dir']) / 'config.yaml'
    try:
        stored = stored_config(yaml.safe_load(saved.read_text()), str(saved))
    except (OSError, yaml.YAMLError, ConfigError):
        stored = None  # no readable config.yaml (an older or hand-made folder): nothing to compare
    changed = [] if stored is None else changed_settings(cfg, stored)
    diff = changes_text(changed, cfg, stored or {})
    if any(origin(origins, k) == 'command line' for k in changed):
        raise ConfigError(f'{saved}: a finished run made with other settings ({diff}); use another run_dir')
    if changed:
        print(f'note: {cfg["run_dir"]} finished with other settings than these files give now ({diff}); '
              f'it is left as it is', file=sys.stderr)
    print(f'{cfg["run_dir"]} is finished already (delete its done file to run again)')


def check_before_work(cfg: dict, resume: bool) -> dict | None:
    """What the config and the files it names decide, checked before the run folder, the data and the offline
    pre-training (hours at paper scale) exist. Returns the checkpoint to resume from, if any."""
    get_method(cfg['method']['name']).check_config(cfg)
    check_initial_weights(cfg)
    last = Path(cfg['run_dir']) / 'checkpoints' / 'last.pth'
    if last.is_file() and not resume:  # starting over would overwrite the checkpoints of a run in progress
        raise ConfigError(f'{cfg["run_dir"]} holds an unfinished run ({last}): add --resume to continue it, or '
                          'delete the folder (or use another run_dir) to start over')
    if not last.is_file():
        return None
    state = load_checkpoint(last, ('method', 'rng', 'progress', 'config'))
    if state.get('format') != CHECKPOINT_FORMAT:
        raise CheckpointError(f'{last}: written by an older run_ocl.py (checkpoint format {state.get("format", 1)}, '
                              f'this one reads {CHECKPOINT_FORMAT}); rerun without --resume in a new run_dir')
    if not isinstance(state['config'], dict):
        raise CheckpointError(f'{last}: holds no config to compare; rerun without --resume in a new run_dir')
    try:
        stored = stored_config(state['config'], str(last))
    except ConfigError as e:
        raise CheckpointError(f'{last}: written with settings this repository no longer has ({e}); rerun without '
                              '--resume in a new run_dir') from None
    changed = changed_settings(cfg, stored)
    if changed:
        raise ConfigError(f'{last}: --resume with a different config (changed: {changes_text(changed, cfg, stored)}'
                          '); use another run_dir or the same settings')
    # the config cannot show a new world generator or loader version: the checkpoint's data record can (none in
    # checkpoints written before it was kept)
    then, now = state.get('data'), data_record(cfg, environment_names(cfg))
    then = None if then is None else comparable_data(then)
    if then is None:
        print(f'note: {last} holds no data record: a world generator or loader version changed since it was '
              'written would go unseen', file=sys.stderr)
    elif then != now:
        moved = ', '.join(f'{k}: {a} -> {b}' for k, a, b in _differences(then, now))
        raise CheckpointError(f'{last}: its environments\' data came from another data root, world generator or '
                              f'loader version ({moved}); rerun without --resume in a new run_dir (in a sweep: '
                              'sweep.py --clean removes the unfinished runs)')
    if stored['num_threads'] != cfg['num_threads']:  # allowed (another machine), but not without a word
        print(f'note: {last} ran with num_threads={stored["num_threads"]}, resumed with {cfg["num_threads"]}: '
              'the rest of the run sums in another order, so its numbers differ in the last bits from an '
              'uninterrupted run', file=sys.stderr)
    return state


def _differences(old, new, prefix: str = '') -> list[tuple[str, object, object]]:
    """(dotted key, old, new) of every leaf where two nested dicts differ ('(none)' for a missing key)."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return [] if old == new else [(prefix or '(record)', old, new)]
    keys = sorted(set(old) | set(new))
    return [d for k in keys for d in _differences(old.get(k, '(none)'), new.get(k, '(none)'),
                                                  f'{prefix}.{k}' if prefix else k)]


def write_results(run_dir: Path, cfg: dict, progress: dict, t_start: float) -> None:
    """results.json (the F1 matrix, mF1, F, per-environment evaluations, config) and then the done marker."""
    f1 = np.asarray(progress['f1'])
    names = [r['env'] for r in progress['rows'][0]]
    results = {'method': cfg['method']['name'], 'seed': cfg['seed'], 'protocol': cfg['protocol'],
               'memory_size': cfg['memory']['size'], 'envs': names, 'f1': f1.tolist(), 'recall_at_1': progress['r1'],
               'mf1': metrics.mean_f1(f1), 'forgetting': metrics.forgetting(f1),
               # the code and the machine that started the run (a resumed run keeps them; log.txt names every
               # process's revision)
               'git': progress.get('git') or git_revision(), 'machine': progress.get('machine') or machine(),
               'time_s': time.time() - t_start, 'mechanisms': progress['mechanisms'],
               'evaluations': progress['rows'], 'config': cfg}
    atomic_write_json(run_dir / 'results.json', results)
    (run_dir / 'done').write_text('ok\n')
    print(f'mF1 {100 * results["mf1"]:.2f}%  F {100 * results["forgetting"]:.2f}%  ({results["time_s"]:.0f} s)'
          f'  -> {run_dir / "results.json"}')


def run_reference(cfg: dict) -> None:
    """A training-free reference row (Scan Context): every environment's test sequences are evaluated once,
    and that row stands for each step of the matrix (it scores the same after every step; forgetting 0)."""
    run_dir = start_run(cfg, 'run_ocl.py', finished='done')
    if run_dir is None:  # finished by another process meanwhile
        return
    t_start, revision = time.time(), git_revision()
    rows = metrics.evaluate_scan_context(load_scan_contexts(cfg), cfg['methods']['scan_context']['num_candidates'])
    print(f'{cfg["method"]["name"]}: F1 ' + ' '.join(f'{r["env"]}={r["max_f1"]:.3f}' for r in rows))
    progress = {'f1': [[r['max_f1'] for r in rows]] * len(rows), 'r1': [[r['recall_at_1'] for r in rows]] * len(rows),
                'rows': [rows] * len(rows), 'mechanisms': [], 'git': revision, 'machine': machine()}
    write_results(run_dir, cfg, progress, t_start)


def main(argv=None) -> None:
    args = parse_args(argv)
    files, overrides = split_args(args.args)
    origins: dict = {}  # where each key was set, for the checks below to name
    cfg = load_config(files, overrides, origins_out=origins)
    if (Path(cfg['run_dir']) / 'done').is_file():  # checked first: a finished run's files stay untouched
        check_finished(cfg, origins)
        return
    if len(environment_names(cfg)) < 2:  # mF1 and F need two steps: fail now, not after the training
        order = f'{cfg["protocol"]}.order'
        raise ConfigError(f'{origin(origins, order)}: key {order}: the protocol needs two or more environments '
                          f'(the first for the offline model, then the streams), got {environment_names(cfg)}')
    if cfg['protocol'] == 'real':  # every method's data folders, before any run folder
        real_roots(cfg, environment_names(cfg))
    if cfg['method']['name'] in REFERENCE_ROWS:
        run_reference(cfg)
        return
    last = Path(cfg['run_dir']) / 'checkpoints' / 'last.pth'
    version = lambda: (last.stat().st_ino, last.stat().st_mtime_ns) if last.is_file() else None  # noqa: E731
    seen = version()  # before the checkpoint is read: a rewrite during the read shows below
    state = check_before_work(cfg, args.resume)
    device = resolve_device(cfg)

    # ==== run folder, seed ====
    # Checked again once this process holds the folder: another one (a second launcher) may have finished the
    # run (start_run then writes nothing) or written a newer checkpoint since the checks above.
    run_dir = start_run(cfg, 'run_ocl.py', finished='done')
    if run_dir is None:
        return
    if version() != seen:
        state = check_before_work(cfg, args.resume)
    rng = seed_everything(cfg['seed'])
    t_start = time.time()

    # ==== data: every environment, BEV caches built on first use ====
    envs = load_environments(cfg)
    names = [e.name for e in envs]
    print('environments: ' + ', '.join(f'{e.name} ({len(e.train)} stream, '
                                       f'{"+".join(str(len(s)) for s in e.tests)} test)' for e in envs))

    # ==== model (offline pre-trained) and method ====
    model = build_model(cfg['model']).to(device)
    ckpt = pretrained_checkpoint(cfg, files, overrides)
    print(f'offline model {ckpt}: {load_weights(model, ckpt)}')
    set_precision(cfg['precision'])
    if cfg['channels_last']:
        model.to(memory_format=torch.channels_last)
    method = get_method(cfg['method']['name'])(model, cfg, envs[0].train.images.shape[1:], device, rng)

    # ==== resume ====
    ckpt_dir = run_dir / 'checkpoints'
    progress = {'env': 1, 'pos': 0, 'f1': [], 'r1': [], 'rows': [], 'mechanisms': [], 'elapsed_s': 0.0,
                'git': git_revision(), 'machine': machine()}
    if state is not None:
        method.load_state_dict(state['method'])
        set_rng_state(rng, state['rng'])
        progress = state['progress']
        t_start = time.time() - progress['elapsed_s']  # time_s counts the killed run's time too
        print(f'resumed at environment {progress["env"]} frame {progress["pos"]}')

    data = data_record(cfg, environment_names(cfg))  # checked again by a --resume (check_before_work)

    def save(name: str) -> None:
        progress['elapsed_s'] = time.time() - t_start
        atomic_torch_save(ckpt_dir / name, {'method': method.state_dict(), 'rng': rng_state(rng),
                                            'progress': progress, 'config': cfg, 'git': git_revision(),
                                            'format': CHECKPOINT_FORMAT, 'data': data})

    def evaluate(step: int) -> None:
        # a method that never trains (source_only) keeps the offline model: its first row is every row
        rows = progress['rows'][0] if progress['rows'] and not method.trains else \
            metrics.evaluate_environments(method.model, envs, device, cfg['ocl']['eval_batch'],
                                          precision=cfg['precision'], channels_last=cfg['channels_last'])
        progress['f1'].append([r['max_f1'] for r in rows])
        progress['r1'].append([r['recall_at_1'] for r in rows])
        progress['rows'].append(rows)
        print(f'after step {step} ({names[step]}): F1 ' +
              ' '.join(f'{n}={v:.3f}' for n, v in zip(names, progress['f1'][-1])))

    if not progress['f1']:
        method.fit([e.train for e in envs], save=lambda: save('last.pth'))  # joint: mid-fit checkpoints
        evaluate(0)
        save('last.pth')

    # ==== the online stream, environment after environment ====
    for e in range(progress['env'], len(envs)):
        if progress['pos'] == 0:
            method.begin_env(e)
        stream = Stream(envs[e].train, env=e, start=progress['pos'])
        bar = tqdm(total=len(stream), initial=stream.next_index, desc=f'{cfg["method"]["name"]} {names[e]}',
                   unit='scan', disable=not cfg['progress'])
        every = cfg['ocl']['ckpt_every']
        with stream_blas_limits():
            while method.trains and (frames := stream.take(cfg['ocl']['stream_batch'])):
                logs = method.observe(frames)
                bar.update(len(frames))
                bar.set_postfix(mem=len(method.stm), **{k: f'{v:.3f}' for k, v in logs.items()})
                progress['pos'] = stream.next_index
                if every and stream.next_index // every > (stream.next_index - len(frames)) // every:
                    save('last.pth')
            bar.close()
            method.end_env(e)
        progress['mechanisms'].append({'env': names[e], **method.counters})  # what each mechanism did
        evaluate(e)
        progress['env'], progress['pos'] = e + 1, 0
        save(f'env{e}.pth')
        save('last.pth')

    write_results(run_dir, cfg, progress, t_start)


if __name__ == '__main__':
    script_main(main)
