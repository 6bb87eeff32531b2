"""Save a sweep's finished runs as one small record file, to commit beside the code that made them.

Tables and figures in README.md and REPRODUCE.md are generated from such files (`tables.py FILE`,
`plots.py ... FILE`), so a number in the docs always has a committed record and a commit behind it.

    python collect.py runs/table3_quick --out results/v6_quick_table3.json
    python tables.py results/v6_quick_table3.json --table 3 --paper
    python collect.py runs/quick --only '*_m100' --seeds 0 1 --out results/v6_budgets.json
    python collect.py runs/quick --only '*_m200' --seeds 0 1 --out results/v6_budgets.json --add   # more runs
    python collect.py runs/quick --only '*_m100' --seeds 2 3 --out results/v6_budgets.json --add   # more seeds

A record keeps what tables and figures read of each results.json (utils.records.RECORD_KEYS: the F1 matrix,
mF1, F, the mechanism counters, the resolved config and the git revision); the sweep's own commit is the
commit the record file is committed with.
"""
from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

from utils.io import atomic_write_json, check_out_file
from utils.records import LOADER_KEYS, RecordError, load_record_file, load_records, only, only_seeds, slim


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=' '.join(__doc__.split('\n\n')[0].split()))  # the first paragraph
    p.add_argument('sweep', type=Path, help='folder of finished runs (runs/<sweep>)')
    p.add_argument('--out', type=Path, required=True, help='record file to write (atomically), e.g. results/x.json')
    p.add_argument('--only', nargs='+', metavar='SETTING',
                   help="only these settings (the folder above a seed folder s<N>, or a run folder of its own; "
                        "shell-style patterns, e.g. '*_m100' joint): one sweep folder can then give several records")
    p.add_argument('--seeds', nargs='+', type=int, metavar='SEED',
                   help='only the runs of these seeds (with --add: the seeds a later session ran beside the '
                        'ones the file holds)')
    p.add_argument('--add', action='store_true',
                   help='keep the records already in --out and add these (runs of a later session: a run folder '
                        'name that the file already holds is an error)')
    args = p.parse_args(argv)
    check_out_file(args.out)
    if not args.sweep.is_dir():
        raise RecordError(f'{args.sweep}: folder not found')
    records = load_records([args.sweep])
    if not records:
        raise RecordError(f'{args.sweep}: no finished run (a run is finished when its folder has `done`)')
    if args.only:
        records = only(records, args.only)
    if args.seeds:
        records = only_seeds(records, args.seeds)
    new = [slim(r, args.sweep) for r in records]
    # a setting or run folder given: its seed folders' runs would lose the setting's name, which tables read
    bare = next((r['run'] for r in new if r['run'] == '.' or re.fullmatch(r's\d+', r['run'])), None)
    if bare is not None:
        if bare == '.':
            raise RecordError(f'{args.sweep}: a run folder; give the sweep folder that holds its setting folder')
        raise RecordError(f'{args.sweep}: a setting folder (its run {bare} lies right below it); give the sweep folder '
                          f'above it, {args.sweep.resolve().parent}, with --only {args.sweep.resolve().name}')
    kept, sweeps = [], [args.sweep.name]
    if args.add:
        if not args.out.is_file():
            raise RecordError(f'{args.out}: --add adds to an existing record file; there is none')
        # as tables.py reads it (a bad file is an error here too), less the keys that the loader adds
        kept = [{k: v for k, v in r.items() if k not in LOADER_KEYS} for r in load_record_file(args.out)]
        # the sweep folders the file's runs came from, this one added (its runs' names are relative to each)
        sweeps = list(dict.fromkeys(json.loads(args.out.read_text())['sweep'].split(', ') + sweeps))
        clash = sorted({r['run'] for r in kept} & {r['run'] for r in new})
        if clash:
            raise RecordError(f'{args.out} already holds {", ".join(clash)}: leave --add out to replace the file')
    revisions = sorted({r.get('git', '?') for r in kept + new})
    atomic_write_json(args.out, {'sweep': ', '.join(sweeps), 'git': revisions,
                                 'records': sorted(kept + new, key=lambda r: r['run'])})
    print(f'{len(new)} runs of {args.sweep} (git {", ".join(revisions)}) -> {args.out}'
          + (f' beside its {len(kept)}' if kept else ''))


if __name__ == '__main__':
    try:
        main()
    except (ValueError, OSError) as e:  # RecordError is a ValueError
        sys.exit(f'error: {e}')
