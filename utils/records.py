"""Finished runs as records: every reporting script (tables.py, plots.py) reads runs only through here.

A record is a finished run's results.json (written by run_ocl.py; `done` marks it finished) plus the
LOADER_KEYS: '_dir', its folder, and '_from', the root (folder or collect.py record file) it was found in.
Nothing here reloads a model; mF1 and F are checked against the record's F1 matrix (utils.cl_scores).
"""
from __future__ import annotations

import fnmatch
import functools
import json
import math
import re
import sys
from pathlib import Path

import numpy as np

from utils import cl_scores

SWITCHES = ('loop_aware_mining', 'memory_forgetting', 'hardness_consolidation')  # methods.oclplace.*
TABLE3_ROWS = {'[a]': (False, False, False), '[b]': (True, False, False), '[c]': (True, True, False),
               '[d]': (True, True, True), '[e]': (True, False, True), '[f]': (False, True, True)}


class RecordError(ValueError):
    """The runs cannot make a table: a malformed results.json (the message names it), or no run at all."""


LOADER_KEYS = ('_dir', '_from')  # what load_records adds to a results.json; never written back
REQUIRED_KEYS = ('method', 'seed', 'protocol', 'memory_size', 'mf1', 'forgetting', 'f1')  # what every report reads

# Keys a committed record keeps of results.json: what tables and figures read (the per-sequence
# 'evaluations' are left out: they are most of the bytes).
RECORD_KEYS = ('method', 'seed', 'protocol', 'memory_size', 'envs', 'f1', 'recall_at_1', 'mf1', 'forgetting',
               'git', 'machine', 'time_s', 'mechanisms', 'config')


def setting(rec: dict) -> str:
    """A run's setting: the folder above its seed folder (e.g. 'oclplace_m500' of oclplace_m500/s0, as sweep.py
    names them); a run folder not named s<seed> is a setting of its own (runs/er of `run_ocl.py run_dir=runs/er`)."""
    folder = Path(rec['run']) if 'run' in rec else Path(rec['_dir'])
    return folder.parent.name if re.fullmatch(r's\d+', folder.name) else folder.name


def only(records: list[dict], patterns: list[str]) -> list[dict]:
    """The records whose setting matches one of the shell-style patterns (e.g. 'oclplace*', er_m500)."""
    kept = [r for r in records if any(fnmatch.fnmatchcase(setting(r), p) for p in patterns)]
    if not kept:
        raise RecordError(f'--only {" ".join(patterns)}: no finished run of these settings')
    return kept


def only_seeds(records: list[dict], seeds: list[int]) -> list[dict]:
    """The records of these seeds (--seeds of collect.py and tables.py)."""
    kept = [r for r in records if r['seed'] in seeds]
    if not kept:
        raise RecordError(f'--seeds {" ".join(map(str, seeds))}: no finished run of these seeds')
    return kept


def _check_values(rec: dict, where: str) -> None:
    """RecordError naming `where` and the key when a value the tables read has the wrong type (a hand-edited or
    foreign file): method a name, seed an int, mF1 and F finite numbers, f1 a non-empty square matrix of them;
    or when mF1 or F is not what that matrix gives."""
    def number(v) -> bool:  # NaN would make every comparison false: no best, no bold
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
    f1 = rec['f1']
    checks = {'method': isinstance(rec['method'], str),
              'seed': isinstance(rec['seed'], int) and not isinstance(rec['seed'], bool),
              'mf1': number(rec['mf1']), 'forgetting': number(rec.get('forgetting', 0.0)),
              'f1': isinstance(f1, list) and len(f1) > 0 and all(isinstance(row, list) and len(row) == len(f1)
                                                 and all(number(v) for v in row) for row in f1)}
    bad = [k for k, ok in checks.items() if not ok]
    if bad:
        raise RecordError(f'{where}: key {bad[0]!r} has a value of the wrong type or a non-finite number '
                          f'({rec[bad[0]]!r:.60})')
    # the tables print the stored mF1 and F: they must be what the record's own F1 matrix gives (Eqs. 21-22),
    # so a hand-edited number cannot reach a table (2e-6: a file whose matrix and numbers are rounded to 6
    # decimals passes, F then being off by up to 1.5e-6; tables print 4 decimals of a fraction)
    matrix = np.array(f1, dtype=np.float64)
    derived = {'mf1': cl_scores.mean_f1(matrix),
               'forgetting': cl_scores.forgetting(matrix) if len(f1) > 1 else 0.0}
    for key, value in derived.items():
        if abs(rec[key] - value) > 2e-6:
            raise RecordError(f'{where}: key {key!r} is {rec[key]:.6f}, but its F1 matrix gives {value:.6f}')


def load_records(roots: list[Path]) -> list[dict]:
    """Every finished run below `roots` (folders: each results.json with a `done` beside it, sorted by path;
    or record files written by collect.py), with its folder under '_dir' and the root it was found in under
    '_from'."""
    records = []
    for root in (Path(r) for r in roots):
        if root.is_file():
            records += load_record_file(root)
    found = sorted((p, root) for root in map(Path, roots) if not root.is_file() for p in root.rglob('results.json'))
    offline = []
    for path, root in found:
        if not (path.parent / 'done').is_file():
            continue  # unfinished (or crashed) run: never reported
        try:
            rec = json.loads(path.read_text())
            missing = [k for k in REQUIRED_KEYS if k not in rec]
        except (UnicodeDecodeError, json.JSONDecodeError, TypeError) as e:
            raise RecordError(f'{path}: not a results object ({e})') from None
        if rec.get('script') == 'train_offline.py':  # an offline model's folder (runs/pretrain): no online run
            offline.append(str(path.parent))
            continue
        if missing:
            raise RecordError(f'{path}: missing keys {missing}')
        _check_values(rec, str(path))
        records.append({**rec, '_dir': str(path.parent), '_from': str(root)})
    if offline:
        print(f'note: skipped {len(offline)} offline-training folder(s) (train_offline.py): {", ".join(offline)}',
              file=sys.stderr)
    return records


def switches(rec: dict) -> tuple[bool, ...]:
    """The run's OCLPlace components (loop-aware mining, memory forgetting, hardness consolidation)."""
    block = rec.get('config', {}).get('methods', {}).get('oclplace', {})
    return tuple(bool(block.get(s, True)) for s in SWITCHES)


@functools.cache
def _paper_methods() -> dict:
    """default.yaml's methods block: every method's settings as the paper has them."""
    from utils.config import load_config
    return load_config()['methods']


def paper_differences(rec: dict) -> list[str]:
    """'key value, paper value' for each setting of the run's own method block that makes it beyond_paper."""
    paper = _paper_methods().get(rec['method'], {})
    block = rec.get('config', {}).get('methods', {}).get(rec['method'], {})
    free = SWITCHES if rec['method'] == 'oclplace' else ()
    return [f'{k} {v}, paper {paper[k]}' for k, v in block.items() if k in paper and k not in free and v != paper[k]]


def beyond_paper_note(records: list[dict], left_out_of: str) -> str | None:
    """One stderr line naming the settings beyond the paper among `records` and what differs, or None."""
    beyond = {}
    for rec in records:
        beyond.setdefault(setting(rec), paper_differences(rec))
    beyond = {name: diff for name, diff in sorted(beyond.items()) if diff}
    if not beyond:
        return None
    return (f'note: left out of {left_out_of} (method settings the paper does not have; tables.py --steps shows '
            f'them): ' + '; '.join(f'{name} ({", ".join(diff)})' for name, diff in beyond.items()))


def beyond_paper(rec: dict) -> bool:
    """A run whose own method's settings (methods.<name>) differ from default.yaml's, the paper's, in a key
    other than OCLPlace's three Table III switches: an extension (configs/extensions/, e.g. OCLPlace's
    current_share 0.5) or a diagnostic variant (ltm_share 0). Tables II and III leave it out (tables.py says
    so on stderr); --steps and --runs show it under its run folder's name. A key only one side has (added or
    removed since the run) does not count. The debug preset's OCLPlace settings (forget_every, pca_dim,
    gamma_s) are such differences: its OCLPlace runs are never in the tables."""
    return bool(paper_differences(rec))


# Config keys in which the seeds of one cell may differ, besides what the run does not read
# (utils.config.run_settings): the seed itself, how and where a run ran (the online thread count and device
# change only last bits; sweep.py keeps the thread count of one sweep fixed), how often it checkpoints, the
# evaluation batch and the world generator's worker count (not part of the world's identity either). The
# offline model's own settings (pretrain.*) all count.
CELL_FREE_KEYS = ('seed', 'progress', 'num_threads', 'device', 'run_dir', 'cache_dir', 'pretrain.run_dir',
                  'ocl.ckpt_every', 'ocl.eval_batch', 'synthetic.world.workers')


def check_one_setting(records: list[dict], cell: str, free: tuple[str, ...] = ()) -> None:
    """RecordError naming two runs and the first config key in which they differ, where the runs of one cell
    (one mean ± std) were made with other settings, say one preset's seeds 0-2 beside another's 3-4 when
    several record files are given; CELL_FREE_KEYS and `free` (dotted keys or blocks) aside, and what the
    runs do not read (utils.config.run_settings). A key only some records have (added or removed between
    their commits) is compared among the records that have it."""
    from utils.config import run_settings
    seen: dict[str, tuple] = {}  # key -> (value, run folder) of the first record that has it
    skip = CELL_FREE_KEYS + free
    for rec in records:
        cfg = {**rec.get('config', {}), 'method': {'name': rec['method']}}
        for key, value in run_settings(cfg).items():
            if any(key == f or key.startswith(f + '.') for f in skip):
                continue
            first = seen.setdefault(key, (value, rec['_dir']))
            if first[0] != value:
                raise RecordError(f'{cell}: runs of other settings in one cell ({key}: {first[0]!r} in '
                                  f'{first[1]}, {value!r} in {rec["_dir"]}); give one preset\'s records '
                                  f'(or --only, --seeds)')


def one_per_seed(records: list[dict], cell: str, free: tuple[str, ...] = ()) -> list[dict]:
    """The runs of one cell (`cell` names it in errors), checked to share their settings (check_one_setting,
    `free` aside), keeping the first run of each seed (by path): the same seed twice would count one run
    twice."""
    check_one_setting(records, cell, free)
    kept: dict[int, dict] = {}
    for rec in records:
        if rec['seed'] in kept:
            print(f'note: seed {rec["seed"]} twice ({kept[rec["seed"]]["_dir"]}, {rec["_dir"]}); '
                  'keeping the first', file=sys.stderr)
        kept.setdefault(rec['seed'], rec)
    return list(kept.values())


def load_record_file(path: Path) -> list[dict]:
    """The records of a sweep saved by collect.py: {'sweep', 'records': [...]}; '_dir' is their run folder,
    '_from' the file."""
    try:
        data = json.loads(Path(path).read_text())
        records = data['records']
        missing = sorted({k for rec in records for k in ('run', *REQUIRED_KEYS) if k not in rec})
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, TypeError, KeyError) as e:
        raise RecordError(f'{path}: not a record file of collect.py ({e})') from None
    if missing:
        raise RecordError(f'{path}: records miss keys {missing}')
    for rec in records:
        _check_values(rec, f'{path}: run {rec["run"]}')
    return [{**rec, '_dir': f'{path}:{rec["run"]}', '_from': str(path)} for rec in records]


def f1_ci95(rec: dict) -> list | None:
    """The bootstrap 95 % interval of every F1 of the matrix, (T, T, 2) nested lists, from a run's per-step
    'evaluations' (or a record file's 'f1_ci95'); None for runs without them."""
    if 'f1_ci95' in rec:
        return rec['f1_ci95']
    steps = rec.get('evaluations')
    if not steps or any('max_f1_ci95' not in row for step in steps for row in step):
        return None
    return [[row['max_f1_ci95'] for row in step] for step in steps]


def slim(rec: dict, root: Path) -> dict:
    """The part of a loaded record that collect.py commits, with its run folder relative to the sweep (the
    per-sequence 'evaluations' shrink to the per-environment intervals 'f1_ci95')."""
    ci = f1_ci95(rec)
    return {'run': str(Path(rec['_dir']).relative_to(root)), **{k: rec[k] for k in RECORD_KEYS if k in rec},
            **({'f1_ci95': ci} if ci is not None else {})}
