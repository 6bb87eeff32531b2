"""The performance summary of a bench.py report (bench.json): one row per target, with what was measured.

`tables.py BENCH.json --bench` prints it, so DESIGN.md's Performance table comes from a committed report
(`results/bench_*.json`), never typed in. Only the sections the report holds give rows; a GPU report
(`make bench-gpu`) adds its CUDA rows and targets.
"""
from __future__ import annotations

import json
from pathlib import Path

from utils.records import RecordError

MARK = {True: '✓', False: '✗', None: '–'}
GPU_SCANS_PER_S = 10.0  # the paper-settings OCLPlace step on a GPU (benchmarks/online.py's docstring)


def _met(ok) -> str:
    return MARK[None if ok is None else bool(ok)]


def _num(v: float) -> str:
    """About 3 significant digits, whole numbers from 100 on: 0.015, 4.65, 163, 1090."""
    return f'{v:.0f}' if abs(v) >= 100 else f'{v:.3g}'


def _ms(v: float) -> str:
    return f'{v / 1e3:.1f} s' if v >= 1e3 else f'{_num(v)} ms'


def _plural(n: int, word: str) -> str:
    return f'{n} {word}' + ('' if n == 1 else 's')


def _bev(s: dict) -> list[tuple[str, str, str]]:
    points = f'{s["scan_points"]:,}'.replace(',', ' ')
    return [(f'density BEV, {points}-point scan, 1 core',
             f'{_ms(s["density_ms"])} (reference pipeline: {_ms(s["density_reference_ms"])}; height image '
             f'{_ms(s["height_ms"])})',
             f'≤ {s["target_density_ms"]:g} ms {_met(s["density_ms"] <= s["target_density_ms"])}, identical output '
             f'{_met(s["identical_to_reference"])}')]


def _batches(preset: dict) -> list[tuple[str, dict]]:
    keys = sorted((k for k in preset if k.startswith('batch_')), key=lambda k: int(k.split('_')[1]))
    return [(k.replace('_', ' '), preset[k]) for k in keys]


def _descriptor(s: dict) -> list[tuple[str, str, str]]:
    """images/s of the fast forward (fp32 NCHW, channels_last, and on GPUs or bf16 CPUs the lower-precision
    forwards) against the official forward. The paper preset's 3× target counts fp32 forwards only: bf16 and
    TF32 compute other numbers than the official fp32 forward."""
    rows = []
    for name, p in s['presets'].items():
        cells = []
        for batch, r in _batches(p):
            cell = (f'{batch}: {_num(r["fast_img_s_median"])} vs {_num(r["official_img_s_median"])} img/s '
                    f'({r["fast_speedup_median"]:.2f}×), channels_last {_num(r["fast_channels_last_img_s_median"])} '
                    f'({r["fast_channels_last_speedup_median"]:.2f}×)')
            for mode in ('tf32', 'bf16', 'bf16_channels_last'):
                if f'fast_{mode}_img_s_median' in r:
                    cell += f', {mode.replace("_", " + ", 1)} {_num(r[f"fast_{mode}_img_s_median"])}'
            cells.append(cell)
        fp32 = max(r[f'{mode}_speedup_median'] for _, r in _batches(p) for mode in ('fast', 'fast_channels_last'))
        rows.append((f'descriptor, {name} preset ({p["image"]}², {p["rotations"]} rot., D = {p["descriptor_dim"]}), '
                     f'{s["device"]}, fast vs official forward, median of {s["repeats"]}', '; '.join(cells),
                     f'≥ 3× in fp32 {_met(fp32 >= 3.0)}' if name == 'paper' else '–'))
    rows.append(('descriptor, fast vs official forward, largest absolute difference', f'{s["max_abs_diff"]:.1g}',
                 f'≤ 1e-4 {_met(s["within_1e-4"])}'))
    cosines = [r['bf16_min_cosine'] for p in s['presets'].values() for _, r in _batches(p) if 'bf16_min_cosine' in r]
    if cosines:
        rows.append(('descriptor, bf16 + channels_last against fp32, smallest cosine', f'{min(cosines):.6f}',
                     f'≥ 0.999 {_met(s["bf16_cosine_ge_0.999"])}'))
    if 'paper_bf16_batch32_ge_2000_img_s' in s:
        rate = s['presets']['paper'].get('batch_32', {}).get('fast_bf16_img_s_median')
        rows.append(('descriptor, paper preset, bf16, batch 32, GPU', '–' if rate is None else f'{_num(rate)} img/s',
                     f'≥ 2000 img/s {_met(s["paper_bf16_batch32_ge_2000_img_s"])}'))
    return rows


def _online(s: dict) -> list[tuple[str, str, str]]:
    rows = []
    for r in s['rows']:
        what = (f'OCLPlace step, {r["preset"]} preset (M = {r["M"]}, D = {r["D"]}, K = {r["K"]}, batch '
                f'{r["batch_size"]}), {r["device"]}' + (f', {r["precision"]}' if r['precision'] != 'fp32' else ''))
        target = f'memory ≤ 10 % {_met(r["targets"]["memory_share_le_0.10"])}'
        if r['preset'] == 'paper' and r['device'].startswith('cuda'):
            target += f'; ≥ {GPU_SCANS_PER_S:g} scans/s {_met(r["scans_per_s"] >= GPU_SCANS_PER_S)}'
        rows.append((what, f'{_ms(r["ms_train"])} train, {_ms(r["ms_embed"])} embed, {_ms(r["ms_memory"])} '
                           f'memory work ({100 * r["memory_share"]:.1f} %), {_num(r["scans_per_s"])} scans/s at '
                           'one step per scan', target))
    return rows


def _eval(s: dict) -> list[tuple[str, str, str]]:
    t, m = s['time_target'], s['memory_target']
    rows = [(f'max-F1 evaluation, N = {t["n"]} × {s["dim"]}-D', f'{t["measured_s"]:.2f} s',
             f'≤ {t["seconds"]:g} s {_met(t["ok"])}')]
    big = next((r for r in s['rows'] if r['n'] == m['n']), None)
    if big is not None:
        rows.append((f'max-F1 evaluation, N = {m["n"]} × {s["dim"]}-D, peak RSS (fresh process)',
                     f'{m["measured_gib"]:.2f} GiB, {big["seconds"]:.0f} s', f'≤ {m["gib"]:g} GiB {_met(m["ok"])}'))
    return rows


def _negatives(s: dict) -> list[tuple[str, str, str]]:
    rows = s['rows']
    mean = sum(r['distinct_negatives_mean'] for r in rows) / len(rows)
    copies = sum(r['positives_that_copy_the_anchor'] for r in rows)
    return [(f'distinct negatives per anchor, OCLPlace path (K = {rows[0]["k"]}, {_plural(len(rows), "seed")})',
             f'{mean:.2f} on average; positives that copy their anchor: {copies}',
             f'K distinct, no copy {_met(s["targets"]["k_distinct_negatives"])}')]


def _loop_closure(s: dict) -> list[tuple[str, str, str]]:
    q = s['query']
    stages = ', '.join(f'{stage} {_ms(q[f"{stage}_p50_ms"])}' for stage in ('bev', 'descriptor', 'search'))
    rows = [(f'loop detector query, {q["database_frames"]} database frames, {_plural(s["threads"], "thread")}',
             f'p50 {_ms(q["query_p50_ms"])} ({stages}), p95 {_ms(q["query_p95_ms"])}',
             f'p95 ≤ 50 ms {_met(q["targets"]["query_p95_le_50ms"])}')]
    for key, where in (('lag_cpu', 'CPU'), ('lag_cuda', 'GPU')):
        if key in s:
            lag = s[key]
            rows.append((f'background learning against a 10 Hz stream, {where}',
                         f'{lag["learned"]} scans learned, {lag["skipped"]} skipped, at most '
                         f'{_plural(lag["frames_behind_max"], "frame")} behind',
                         f'none skipped {_met(s["targets"]["cuda_keeps_up_10hz"])}' if key == 'lag_cuda' else '–'))
    return rows


SECTIONS = {'bev': _bev, 'descriptor': _descriptor, 'online': _online, 'eval': _eval, 'negatives': _negatives,
            'loop_closure': _loop_closure}


def _series(rows: list[dict], key: str, fmt=None) -> str:
    """The values of one key over the rows, 'a / b / c'."""
    return ' / '.join((fmt or _num)(r[key]) for r in rows)


def _scaling(sections: dict) -> list[str]:
    """| grows with | values | rows: BEV time over scan size, evaluation over N, memory work over M (all on
    the CPU, in a GPU report too)."""
    rows = []
    if 'bev' in sections:
        sc = sections['bev']['scaling']
        rows.append((f'scan size: density BEV at {_series(sc, "points", lambda n: f"{n // 1000}k")} points',
                     f'{_series(sc, "density_fast_ms")} ms'))
    if 'eval' in sections:
        ev = sections['eval']['rows']
        rows.append((f'N: max-F1 evaluation at N = {_series(ev, "n", str)} ({sections["eval"]["dim"]}-D)',
                     f'{_series(ev, "seconds")} s, peak RSS {_series(ev, "peak_rss_gib", lambda v: f"{v:.2f}")} GiB'))
    if 'online' in sections:
        sm = sections['online']['scaling_M']
        share = _series(sm, 'memory_share', lambda v: f'{100 * v:.1f}')
        rows += [(f'M: OCLPlace memory work per frame, CPU preset on the CPU, M = {_series(sm, "M", str)}',
                  f'{_series(sm, "ms_memory")} ms, which is {share} % of a step'),
                 ('M: insertion + mining per step', f'{_series(sm, "ms_insert_and_mining")} ms'),
                 ('M: one forgetting pass', f'{_series(sm, "ms_forgetting_pass")} ms'),
                 ('M: one training step', f'{_series(sm, "ms_train")} ms')]
    return ['| grows with | values |', '|---|---|', *(f'| {w} | {v} |' for w, v in rows)] if rows else []


def load(path: Path) -> dict:
    """A bench.py report; a RecordError naming `path` for a file that is not JSON."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RecordError(f'{path}: not a bench.py report ({e})') from None


def summary(report: dict, source: str) -> str:
    """Markdown: the machine line, | what | measured | target | for each section of the report, then how the
    costs grow (scan size, N, M) where the report measured it."""
    try:
        m, sections = report['machine'], report['sections']
        head = (f'`bench.py{" --quick" if report.get("quick") else ""}` on {m["cpu"]} ({m["cores"]} cores, '
                f'{_plural(m["torch_threads"], "torch thread")}{", " + m["gpu"] if m.get("gpu") else ""}), '
                f'torch {m["torch"]}, commit {m["git"]}, {m["date"]}:')
        rows = [row for name, fn in SECTIONS.items() if name in sections for row in fn(sections[name])]
        scaling = _scaling(sections)
    except (KeyError, TypeError, ValueError, ZeroDivisionError, AttributeError) as e:
        raise RecordError(f'{source}: not a bench.py report ({type(e).__name__}: {e})') from None
    if not rows:
        raise RecordError(f'{source}: a bench.py report without any section')
    lines = [head, '', '| what | measured | target |', '|---|---|---|', *(f'| {w} | {v} | {t} |' for w, v, t in rows)]
    return '\n'.join(lines + (['', 'How the costs grow:', '', *scaling] if scaling else [])) + '\n'
