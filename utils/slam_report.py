"""The SLAM demo's report (Markdown) from its results.json: slam_demo.py prints it after a run, and
`tables.py --slam FILE` prints it from a committed record for the docs, so REPRODUCE.md's SLAM numbers come
from a record, never typed in.
"""
from __future__ import annotations

import json
from pathlib import Path

from utils.records import RecordError

RECORD_KEYS = ('envs', 'scores', 'latency_ms', 'lag', 'odometry_error_m')  # what the report reads


def load(path: Path) -> dict:
    """A slam_demo.py results.json; a RecordError naming `path` (and the missing keys) for any other file."""
    try:
        rec = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RecordError(f'{path}: not a slam_demo.py results.json ({e})') from None
    missing = [k for k in RECORD_KEYS if not isinstance(rec, dict) or k not in rec]
    if missing:
        raise RecordError(f'{path}: not a slam_demo.py results.json (missing {", ".join(missing)})')
    return rec


def markdown(rec: dict) -> str:
    """Closure precision / recall / F1 per detector and environment, OCLPlace's latency per stage, the 10 Hz
    background-learning lag, the odometry error of each test sequence and the run time."""
    envs = rec['envs']
    lines = ['Closure precision / recall / F1 against the ground truth (mean over test sequences):', '',
             '| detector | ' + ' | '.join(f'{e} P / R / F1' for e in envs) + ' | mean F1 |',
             '|---' * (len(envs) + 2) + '|']
    shown = {name: per_env for name, per_env in rec['scores'].items() if per_env}  # empty: not installed
    for name, per_env in shown.items():
        cells = [f'{r["precision"]:.2f} / {r["recall"]:.2f} / **{r["f1"]:.3f}**' if (r := per_env.get(e)) else '–'
                 for e in envs]
        mean = sum(r['f1'] for r in per_env.values()) / len(per_env)
        lines.append(f'| {name} | ' + ' | '.join(cells) + f' | {mean:.3f} |')
    absent = [name for name in rec['scores'] if name not in shown]
    if absent:
        lines += ['', f'Not installed for this run: {", ".join(absent)}.']
    lines += ['', 'OCLPlace online, wall ms per scan (sync learning: the learning stage runs after each answer):',
              '', '| stage | p50 | p95 |', '|---|---:|---:|']
    lines += [f'| {stage} | {v["p50"]:.1f} | {v["p95"]:.1f} |' for stage, v in rec['latency_ms'].items()]
    lag = rec['lag']
    lines += ['', f'Background learning against a 10 Hz stream: {lag["learned"]} scans learned, {lag["skipped"]} '
                  f'skipped (queue full), at most {lag["frames_behind_max"]} scans / {lag["seconds_behind_max"]:.1f} s '
                  f'behind (p95 {lag["frames_behind_p95"]:.0f} scans), {lag["learn_ms_per_frame_mean"]:.0f} ms '
                  f'learning per scan, {lag["catch_up_s"]:.1f} s to catch up after the last scan.',
              '', 'Odometry error (m, against the ground truth): ' + ', '.join(
                  f'{"/".join(seq.split("/")[-2:])} {e["max_m"]:.1f} at most, {e["final_m"]:.1f} at the end'
                  for seq, e in rec['odometry_error_m'].items()) + '.']  # keys: <env>/<sequence> (earlier
                  # records: <env>/<env>/<sequence>)
    if 'time_s' in rec:
        lines += ['', f'The whole run: {rec["time_s"] / 60:.1f} min at commit {rec.get("git", "?")}.']
    return '\n'.join(lines) + '\n'
