"""Table II (methods x memory size M) and Table III (OCLPlace ablations) from finished runs only.

Reads every results.json below the given folders whose run has a `done` file (DomainBed's reporting.load_records
+ collect_results) and reports mF1 (Eq. 21) and forgetting F (Eq. 22) in percent as mean ± std over seeds (std:
sample standard deviation, ddof = 1; the paper does not say which). The best value of each column is bold
(highest mF1, lowest F) when the column has two or more rows to compare. Rows follow the paper; one table per
protocol (synthetic, real) found in the runs. A cell of one seed shows its value alone (no ± 0.00).

    python tables.py runs/table2 runs/table3           # Markdown
    python tables.py runs/table2 --table 2 --latex     # booktabs LaTeX
    python tables.py runs/quick --paper                # the paper's numbers beside ours
    python tables.py runs/quick --steps --only 'er*'   # F1 after each step of some settings (--mechanisms too)
    python tables.py runs/quick --benchmark            # the embedded benchmark's design targets, met or not
    python tables.py runs/quick --cost                 # run time per setting and in all
    python tables.py runs/quick --runs --only 'finetune*'   # every run's mF1, F, seed and commit, a row each
    python tables.py results/slam_demo_campus_cpu.json --slam   # the SLAM demo's closure scores and latency
    python tables.py results/v6_world_cpu.json --world    # a world's revisits (prepare.py --stats --out)
    python tables.py results/bench_cpu.json --bench       # the performance targets of a bench.py report
    python tables.py --docs README.md REPRODUCE.md DESIGN.md   # regenerate their marked tables (--check: compare)

A table in the docs stands between `<!-- tables.py ARGS -->` and `<!-- end tables.py -->` lines; `--docs`
replaces what is between them by the output of `tables.py ARGS` (roots relative to the document's folder), so
the docs' numbers come from committed records, never typed in. `--check` changes nothing and fails, naming the
file and line, where a block differs from what its records print now. Both fail where the prose quotes a result
(a number with a decimal point, with its ± std if any, and no unit; code and inline code are skipped) that no
block of its file prints (`typed_in`), so a quote goes stale loudly.

Table II takes every Table II method at every M, OCLPlace only with its three components on, and the reference
rows Scan Context (training-free), source-only (the offline model, no memory) and joint (the upper bound),
repeated under every M and never bold; Table III takes the OCLPlace runs at M = --ablation-memory (500, as in
the paper). A cell keeps one run per seed, and its runs must share their settings (utils.records.
check_one_setting: records of two presets given together stop with the key that differs; pick one with
--only or --seeds). † marks a cell that Welch's t-test over the seeds does not separate from its column's
best at 95 % (`unresolved`).
"""
from __future__ import annotations

import argparse
import re
import shlex
import sys
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from datasets.revisits import format_stats, load_stats
from utils import bench_report, slam_report
from utils.io import atomic_write_text, check_out_file
from utils.records import (TABLE3_ROWS, RecordError, beyond_paper, beyond_paper_note, f1_ci95, load_records,
                           one_per_seed, only, only_seeds, setting, switches)

TABLE2_METHODS = {'scan_context': 'Scan Context', 'source_only': 'Source-only', 'joint': 'Joint (upper bound)',
                  'finetune': 'Fine-tuning', 'lwf': 'LwF', 'ewcpp': 'EWC++', 'agem': 'A-GEM', 'er': 'ER',
                  'incloud': 'InCloud', 'oclplace': 'OCLPlace'}

# Reference rows: they learn nothing online, so their runs stand under every M, above the methods, never bold.
# Scan Context (training-free, methods.REFERENCE_ROWS), source-only (the offline model, no online learning) and
# joint (trained on every environment at once before the first evaluation: the upper bound).
REFERENCES = ('scan_context', 'source_only', 'joint')
REFERENCE_FREE = ('memory',)  # they store nothing, so their runs at every M pool into one cell

# The paper's numbers, typed in from its Table II and Table III: (mF1 mean, std), (F mean, std), in %.
PAPER_TABLE2 = {
    'finetune': {100: ((73.83, 2.79), (11.88, 3.64)), 200: ((71.53, 1.89), (13.70, 2.82)),
                 500: ((68.67, 2.80), (17.16, 3.44)), 1000: ((70.46, 2.91), (14.40, 2.80))},
    'lwf': {100: ((68.42, 3.72), (4.36, 2.03)), 200: ((66.88, 3.55), (4.99, 1.43)),
            500: ((67.11, 5.75), (4.02, 2.32)), 1000: ((68.48, 3.01), (3.95, 1.04))},
    'ewcpp': {100: ((70.48, 4.91), (3.90, 3.05)), 200: ((73.93, 4.77), (5.30, 3.65)),
              500: ((77.00, 2.28), (2.90, 2.02)), 1000: ((79.62, 5.40), (2.92, 2.30))},
    'agem': {100: ((74.52, 3.36), (6.14, 3.48)), 200: ((72.11, 2.10), (6.96, 3.55)),
             500: ((74.57, 4.21), (5.50, 2.83)), 1000: ((75.43, 1.94), (5.68, 2.20))},
    'er': {100: ((74.91, 4.39), (5.64, 1.99)), 200: ((79.38, 1.27), (2.62, 1.25)),
           500: ((81.40, 1.92), (2.95, 0.47)), 1000: ((83.33, 1.95), (3.35, 2.34))},
    'incloud': {100: ((76.99, 1.16), (2.24, 0.68)), 200: ((78.29, 2.22), (1.51, 0.73)),
                500: ((81.15, 0.92), (1.19, 0.73)), 1000: ((82.07, 1.50), (1.58, 0.89))},
    'oclplace': {100: ((79.76, 1.44), (2.35, 1.42)), 200: ((81.32, 2.72), (2.12, 1.33)),
                 500: ((83.96, 1.89), (1.67, 1.44)), 1000: ((84.69, 1.02), (2.10, 1.81))},
}
PAPER_TABLE3 = {'[a]': ((81.27, 2.42), (3.06, 1.97)), '[b]': ((82.50, 0.89), (3.40, 0.91)),
                '[c]': ((83.05, 1.49), (3.02, 1.01)), '[d]': ((83.96, 1.89), (1.67, 1.44)),
                '[e]': ((83.77, 2.09), (2.11, 1.38)), '[f]': ((82.26, 1.64), (2.75, 2.16))}


@dataclass
class Stat:
    mean: float     # %
    std: float      # %, 0 for a single run
    n: int          # seeds; 0 for the paper's numbers


@dataclass
class Column:
    label: str      # header text, e.g. 'mF1 (%) ↑'
    group: str      # spanning header above it, e.g. 'M = 100' ('' for none)
    better: str     # 'max' or 'min': which value is bold


@dataclass
class Table:
    title: str
    label_headers: list[str]                      # headers of the leading text columns
    columns: list[Column]                         # the value columns
    rows: list[tuple[list, list[Stat | None]]]    # (label cells: str or bool mark, value cells; None = no runs)
    references: int = 0                           # leading rows shown for reference, never bold (REFERENCES)


def stats(records: list[dict], cell: str, free: tuple[str, ...] = ()) -> tuple[Stat, Stat] | None:
    """(mF1, F) over the runs of one cell (`cell` names it in errors; `free`: config keys its runs may differ
    in, utils.records.check_one_setting), in %; None when the cell has no run."""
    if not records:
        return None
    runs, out = one_per_seed(records, cell, free), []
    for key in ('mf1', 'forgetting'):
        v = 100.0 * np.array([r[key] for r in runs])
        out.append(Stat(float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0, len(v)))
    return out[0], out[1]


def paper(pair: tuple | None) -> tuple[Stat | None, Stat | None]:
    return (None, None) if pair is None else (Stat(*pair[0], 0), Stat(*pair[1], 0))


# ==== the two tables ====

def table2_runs(records: list[dict]) -> list[dict]:
    """The runs Table II reports: its methods, OCLPlace only with its three components on, nothing beyond the
    paper."""
    return [r for r in records if r['method'] in TABLE2_METHODS and not beyond_paper(r) and
            (r['method'] != 'oclplace' or all(switches(r)))]


def table2(records: list[dict], protocol: str, with_paper: bool) -> Table | None:
    full = table2_runs(records)
    sizes = sorted({r['memory_size'] for r in full if r['method'] not in REFERENCES}) or \
        sorted({r['memory_size'] for r in full})
    methods = [m for m in TABLE2_METHODS if any(r['method'] == m for r in full)]
    if not methods:
        return None
    columns, rows = [], []
    for m_size in sizes:
        group = f'M = {m_size}'
        columns += [Column('mF1 (%) ↑', group, 'max')] + [Column('paper', group, 'max')] * with_paper
        columns += [Column('F (%) ↓', group, 'min')] + [Column('paper', group, 'min')] * with_paper
    for method in methods:
        cells: list[Stat | None] = []
        for m_size in sizes:
            ours = stats([r for r in full if r['method'] == method and
                          (method in REFERENCES or r['memory_size'] == m_size)],
                         f'Table II, {TABLE2_METHODS[method]} at M = {m_size}',
                         REFERENCE_FREE if method in REFERENCES else ()) or (None, None)
            theirs = paper(PAPER_TABLE2.get(method, {}).get(m_size))  # the paper has no reference rows
            cells += [ours[0], theirs[0], ours[1], theirs[1]] if with_paper else list(ours)
        rows.append(([TABLE2_METHODS[method]], cells))
    return Table(f'Table II: quantitative results under the OCL protocol ({protocol})', ['Method'], columns, rows,
                 references=sum(m in REFERENCES for m in methods))


def table3(records: list[dict], protocol: str, with_paper: bool, memory_size: int) -> Table | None:
    with_paper = with_paper and memory_size == 500  # the paper's Table III is at M = 500 only
    runs = [r for r in records if r['method'] == 'oclplace' and r['memory_size'] == memory_size and
            not beyond_paper(r)]
    columns = [Column('mF1 (%) ↑', '', 'max')] + [Column('paper', '', 'max')] * with_paper
    columns += [Column('F (%) ↓', '', 'min')] + [Column('paper', '', 'min')] * with_paper
    rows = []
    for tag, flags in TABLE3_ROWS.items():
        ours = stats([r for r in runs if switches(r) == flags], f'Table III, row {tag}')
        if ours is None:
            continue
        theirs = paper(PAPER_TABLE3[tag])
        rows.append(([tag, *flags], [ours[0], theirs[0], ours[1], theirs[1]] if with_paper else list(ours)))
    if not rows:
        return None
    return Table(f'Table III: ablation study for dual memory, M = {memory_size} ({protocol})',
                 ['', 'Loop-aware mining', 'Memory forgetting', 'Hardness consolidation'], columns, rows)


# ==== rendering ====

def best(table: Table) -> list[float | None]:
    """Per value column, the best mean as displayed (2 decimals), so that ties are all bold; None where fewer
    than two ranked rows (not the reference rows) have a value, since a lone value is not best of anything."""
    out = []
    for k, col in enumerate(table.columns):
        values = [round(cells[k].mean, 2) for _, cells in table.rows[table.references:] if cells[k] is not None]
        out.append((max if col.better == 'max' else min)(values) if len(values) > 1 else None)
    return out


def bold_at(table: Table) -> list[list[float | None]]:
    """Per row and value column, the mean a cell must show to be bold: best() for a ranked row, None for a
    reference row (never best of anything, though its value may tie the best)."""
    tops = best(table)
    return [[None] * len(tops) if i < table.references else tops for i in range(len(table.rows))]


def unresolved(a: Stat, b: Stat) -> bool:
    """True where Welch's two-sided t-test over the seeds does not separate the two means at 95 %:
    |m_a - m_b| < t_0.975(df) sqrt(s_a^2/n_a + s_b^2/n_b), df by Welch-Satterthwaite: 8 for 5 seeds each with
    equal stds (t = 2.31, not the normal 1.96), falling towards 4 as one std dominates (t = 2.78). Cells whose
    seeds agree exactly (std 0 on both sides) are separated by any gap."""
    from scipy.stats import t as student_t
    va, vb = a.std ** 2 / a.n, b.std ** 2 / b.n
    if va + vb == 0:
        return a.mean == b.mean
    df = (va + vb) ** 2 / (va ** 2 / (a.n - 1) + vb ** 2 / (b.n - 1))
    return bool(abs(a.mean - b.mean) < student_t.ppf(0.975, df) * (va + vb) ** 0.5)


def within_noise(table: Table) -> list[list[bool | None]]:
    """Per row and value column of the ranked rows (not the references), against the column's best cell (of
    the cells with the top mean as displayed, the first with the most seeds): True where `unresolved`, False where resolved, None where untested because
    either cell has one seed (the paper's cells, n = 0, and the best cell itself are False). A mark says the
    seeds cannot tell the cell from the best; no mark proves no gap beyond the test's 95 %."""
    tops, ranked = best(table), table.rows[table.references:]
    marks: list[list[bool | None]] = [[False] * len(table.columns) for _ in table.rows]
    for k, top in enumerate(tops):
        if top is None:
            continue
        tied = [cells[k] for _, cells in ranked if cells[k] is not None and round(cells[k].mean, 2) == top]
        winner = max(tied, key=lambda c: c.n)  # the first of the most seeds: a one-seed tie tests nothing
        for i, (_, cells) in enumerate(ranked, start=table.references):
            c = cells[k]
            if c is None or c.n == 0 or round(c.mean, 2) == top:
                continue
            marks[i][k] = None if min(c.n, winner.n) < 2 else unresolved(c, winner)
    return marks


def usual_seeds(table: Table) -> int:
    """The most common seed count of our cells (the fewest on a tie); cells with another count show theirs."""
    counts = Counter(c.n for _, cells in table.rows for c in cells if c is not None and c.n)
    return min(counts, key=lambda n: (-counts[n], n)) if counts else 0


def seeds_note(table: Table) -> str:
    """E.g. 'mean ± std over 5 seeds per cell; best per column in bold; † ...' or 'one seed per cell'."""
    ns = sorted({c.n for _, cells in table.rows for c in cells if c is not None and c.n})
    usual = usual_seeds(table)
    if ns == [1]:
        note = 'one seed per cell, so no std'
    elif usual == 1:  # e.g. a sweep half done: most cells have one seed so far
        note = 'one seed per cell (no std) unless shown as (n = k), then mean ± std'
    else:
        note = f'mean ± std over {usual} seeds per cell' + (', other counts shown as (n = k)' if len(ns) > 1 else '')
        note += '; one-seed cells show the value alone' if ns[0] == 1 else ''
    if any(top is not None for top in best(table)):
        note += '; best per column in bold'
    marks = [m for row in within_noise(table) for m in row]
    if any(m is True for m in marks):
        note += "; † not separated from the best at 95 % (Welch's t-test over seeds)"
    if any(m is None for m in marks) and ns != [1]:
        note += '; cells of one seed, or beside a one-seed best, are not tested'
    if any(c.label.startswith('F ') for c in table.columns):
        note += ('; F: Eq. 22 with L_t = {t..T-1}: the best F1 on an environment from the step that learned it '
                 'to the one before the last, minus the final F1')
    return note


def cell_text(s: Stat, usual: int, pm: str) -> str:
    """'mean ± std', the value alone for one seed, and the seed count where it is not the usual one."""
    text = f'{s.mean:.2f}{pm}{s.std:.2f}' if s.n != 1 else f'{s.mean:.2f}'
    return text + (f' (n = {s.n})' if s.n and s.n != usual else '')


def markdown(table: Table) -> str:
    usual = usual_seeds(table)

    def cell(s: Stat | None, top: float | None, noise: bool | None) -> str:
        if s is None:
            return '–'
        text = cell_text(s, usual, ' ± ')
        return f'**{text}**' if round(s.mean, 2) == top else text + (' †' if noise else '')

    head = table.label_headers + [f'{c.group} {c.label}'.strip() for c in table.columns]
    lines = [f'**{table.title}** ({seeds_note(table)})', '', '| ' + ' | '.join(head) + ' |',
             '|' + '---|' * len(table.label_headers) + '---:|' * len(table.columns)]
    for (labels, cells), tops, noise in zip(table.rows, bold_at(table), within_noise(table)):
        marks = [('✓' if v else '✗') if isinstance(v, bool) else v for v in labels]
        lines.append('| ' + ' | '.join(marks + [cell(s, t, z) for s, t, z in zip(cells, tops, noise)]) + ' |')
    return '\n'.join(lines) + '\n'


# LaTeX for the text of labels and notes: its special characters escaped, our symbols in math mode
TEX_TEXT = str.maketrans({'\\': '\\textbackslash{}', '&': '\\&', '%': '\\%', '$': '\\$', '#': '\\#',
                          '_': '\\_', '{': '\\{', '}': '\\}', '~': '\\textasciitilde{}',
                          '^': '\\textasciicircum{}', '±': '$\\pm$', '†': '$^\\dagger$', '↑': '$\\uparrow$',
                          '↓': '$\\downarrow$', '→': '$\\rightarrow$', '≤': '$\\leq$', '≥': '$\\geq$',
                          '×': '$\\times$'})


def tex_text(text: str) -> str:
    return text.translate(TEX_TEXT)


def latex(table: Table) -> str:
    usual = usual_seeds(table)

    def cell(s: Stat | None, top: float | None, noise: bool | None = False) -> str:
        if s is None:
            return '--'
        text = cell_text(s, usual, ' \\pm ')
        return f'$\\mathbf{{{text}}}$' if round(s.mean, 2) == top else f'${text}' + ('^\\dagger' if noise else '') + '$'

    def tex(label: str) -> str:
        text = tex_text(label)
        return '{' + text + '}' if text.startswith('[') else text  # `\\ [a]` would read [a] as a row skip

    n_lab = len(table.label_headers)
    lines = ['% ' + table.title + ' (' + seeds_note(table) + ')', '\\begin{tabular}{' + 'l' * n_lab +
             'c' * len(table.columns) + '}', '\\toprule']
    groups = list(dict.fromkeys(c.group for c in table.columns))
    if groups != ['']:
        spans = [sum(c.group == g for c in table.columns) for g in groups]
        lines.append(' & ' * n_lab + ' & '.join(f'\\multicolumn{{{n}}}{{c}}{{${g.replace(" ", "")}$}}'
                                                 for g, n in zip(groups, spans)) + ' \\\\')
        starts = np.cumsum([n_lab + 1] + spans[:-1])
        lines.append(' '.join(f'\\cmidrule(lr){{{s}-{s + n - 1}}}' for s, n in zip(starts, spans)))
    lines += [' & '.join(table.label_headers + [tex(c.label) for c in table.columns]) + ' \\\\', '\\midrule']
    for (labels, cells), tops, noise in zip(table.rows, bold_at(table), within_noise(table)):
        marks = [('\\checkmark' if v else '$\\times$') if isinstance(v, bool) else tex(v) for v in labels]
        lines.append(' & '.join(marks + [cell(s, t, z) for s, t, z in zip(cells, tops, noise)]) + ' \\\\')
    # the note as a paragraph under the table (a table cell would not wrap it, and would widen the table to
    # its length), so that the typeset table explains its † and its cells without ±
    return '\n'.join(lines + ['\\bottomrule', '\\end{tabular}', '\\par\\smallskip',
                              f'{{\\footnotesize {tex_text(seeds_note(table))}\\par}}']) + '\n'


# Mechanism counters (results.json 'mechanisms', summed over a run's online environments): column -> key.
# 'Alg. 1 passes' counts OCLPlace's scoring passes, which run with memory_forgetting off too (they fill the LTM).
MECHANISM_COLUMNS = {'frames': 'frames', 'pairs': 'pairs_formed', 'STM replaced': 'stm_replaced',
                     'STM dropped': 'stm_dropped', 'Alg. 1 passes': 'forget_passes', 'pairs pruned': 'pairs_pruned',
                     'LTM in': 'ltm_inserted', 'LTM evicted': 'ltm_evicted', 'LTM budget drop': 'ltm_budget_dropped',
                     'steps': 'steps'}


def source_names(records: list[dict]) -> dict[str, str] | None:
    """Each record's root ('_from') -> its name in a 'from' column: the file or folder name, or the path where
    names are ambiguous; None when every record comes from one root (no column)."""
    sources = sorted({rec['_from'] for rec in records})
    if len(sources) < 2:
        return None
    names = {src: Path(src).name for src in sources}
    if len(set(names.values())) < len(names) or '' in names.values():
        names = {src: src for src in sources}
    return names


def mechanisms(records: list[dict]) -> str:
    """Markdown: what each mechanism did in each run (sums over its online environments), with the share of
    positives by rule of Eq. 16, the distinct negatives per anchor and, where an A-GEM run counted them, its
    projected steps (– for the other methods). Runs without counters are left out; runs from several record
    files or folders get a 'from' column, as in per_run."""
    names = source_names(records)
    rows = []
    for rec in sorted((r for r in records if r.get('mechanisms')), key=lambda r: (setting(r), r['seed'], r['_from'])):
        total = Counter()
        for env in rec['mechanisms']:
            total.update({k: v for k, v in env.items() if k != 'env'})
        anchors = max(total.get('anchors', 0), 1)
        shares = [f'{100 * total.get(f"positives_{b}", 0) / anchors:.0f}' for b in ('loop', 'partner', 'nearest')]
        rows.append([setting(rec), str(rec['seed']),
                     *(str(total.get(k, 0)) for k in MECHANISM_COLUMNS.values()), *shares,
                     f'{total.get("negatives", 0) / anchors:.2f}',
                     f'{100 * total.get("anchors_with_k_negatives", 0) / anchors:.0f}',
                     f'{100 * total["projected_steps"] / max(total["reference_steps"], 1):.0f}'
                     if 'reference_steps' in total else '–'] + ([names[rec['_from']]] if names else []))
    if not rows:
        return ''
    header = ['run', 'seed', *MECHANISM_COLUMNS, 'loop %', 'partner %', 'nearest %', 'negatives / anchor',
              'anchors with K %', 'A-GEM projected %'] + (['from'] if names else [])
    agem = len(header) - 1 - bool(names)
    if all(r[agem] == '–' for r in rows):  # no A-GEM run (or only runs made before it counted): no column
        header, rows = header[:agem] + header[agem + 1:], [r[:agem] + r[agem + 1:] for r in rows]
    return '\n'.join(['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)] +
                      ['| ' + ' | '.join(r) + ' |' for r in rows]) + '\n'


def steps(records: list[dict]) -> str:
    """Markdown, one table per setting (run folder): F1 (%) on each environment after each step (Fig. 3's
    numbers), mean ± std over seeds, with the mean over environments (the last row's is mF1) and, below, the
    last step's R@1 and, for one seed, its bootstrap 95 % interval. A method that never changes its model
    (Scan Context, source-only) gets one row for every step."""
    groups: dict[str, list[dict]] = {}
    for rec in records:  # in the order given, so that a seed found twice keeps the same run as Table II
        groups.setdefault(setting(rec), []).append(rec)
    out = []
    for name in sorted(groups):
        recs = one_per_seed(groups[name], name)
        envs = recs[0]['envs']
        f1 = 100 * np.array([r['f1'] for r in recs])                      # (S, T, T)
        f1 = np.concatenate([f1, f1.mean(axis=2, keepdims=True)], axis=2)  # + the mean over environments
        mean, std = f1.mean(0), (f1.std(0, ddof=1) if len(recs) > 1 else np.zeros(f1.shape[1:]))

        def cell(i: int, j: int) -> str:
            return f'{mean[i, j]:.1f}' + (f' ± {std[i, j]:.1f}' if len(recs) > 1 else '')
        same = np.allclose(f1, f1[:, -1:, :])
        labels = ['every step'] if same else [f'{i} ({e})' for i, e in enumerate(envs)]
        rows = [[label, *(cell(len(envs) - 1 if same else i, j) for j in range(len(envs) + 1))]
                for i, label in enumerate(labels)]
        r1 = 100 * np.array([r['recall_at_1'][-1] for r in recs]).mean(0)
        rows.append(['R@1, last step', *(f'{v:.1f}' for v in r1), f'{r1.mean():.1f}'])
        ci = f1_ci95(recs[0])
        if len(recs) == 1 and ci is not None:
            rows.append(['95 % interval, last step', *(f'{100 * lo:.1f}-{100 * hi:.1f}' for lo, hi in ci[-1]), ''])
        seeds = f'{len(recs)} seed' + ('s' if len(recs) > 1 else '')
        memory = '' if recs[0]['method'] in REFERENCES else f', M = {recs[0]["memory_size"]}'
        header = ['after step', *envs, 'mean']
        out.append('\n'.join([f'**{name}** ({recs[0]["method"]}{memory}, {seeds}): max F1 (%)',
                               '', '| ' + ' | '.join(header) + ' |', '|---|' + '---:|' * (len(header) - 1)]
                              + ['| ' + ' | '.join(r) + ' |' for r in rows]) + '\n')
    return '\n'.join(out)


def cost(records: list[dict]) -> str:
    """Markdown: each setting's run time (results.json time_s: a run's wall time from its start, so the first
    run of a fresh sweep also counts building the world, the BEV caches and the offline model) over its seeds,
    with torch threads and machine, then the total and, when every run had one thread, what it comes to on the
    machine's cores side by side, as sweep.py's workers run them."""
    groups: dict[str, list[dict]] = {}
    for rec in records:
        groups.setdefault(setting(rec), []).append(rec)
    rows, total, machines, all_threads = [], 0.0, set(), set()
    for name in sorted(groups):
        runs = [r for r in one_per_seed(groups[name], name) if 'time_s' in r]
        if not runs:
            continue
        t = np.array([r['time_s'] for r in runs])
        threads = sorted({r.get('config', {}).get('num_threads', 0) for r in runs})
        all_threads.update(threads)
        machines |= {(r.get('machine') or {}).get('cpu', '?') + f" × {(r.get('machine') or {}).get('cores', '?')}"
                     for r in runs}
        rows.append(f'| {name} | {len(runs)} | {", ".join(map(str, threads))} | {t.min():.0f}-{t.max():.0f} | '
                    f'{t.sum():.0f} |')
        total += float(t.sum())
    if not rows:
        raise RecordError('none of the finished runs records its time_s')
    cores = [(r.get('machine') or {}).get('cores') for r in records]
    lines = ['| setting | seeds | torch threads | s per run | s in all |', '|---|---:|---:|---:|---:|', *rows, '',
             f'{total:.0f} s of run time in all ({total / 3600:.2f} h) on {", ".join(sorted(machines))}']
    if all(cores) and len(set(cores)) == 1 and all_threads == {1}:
        lines[-1] += f'; about {total / 3600 / cores[0]:.2f} h on {cores[0]} one-thread workers (run time / workers)'
    return '\n'.join(lines) + '\n'


def per_run(records: list[dict]) -> str:
    """Markdown: one row per finished run (setting, seed, method, M, mF1, F, time_s, commit), sorted by setting
    and seed: the single seeds behind a table's mean ± std. Runs read from several record files or folders get
    a column naming which (the same seed of one setting may stand in two records)."""
    names = source_names(records)
    rows = []
    for rec in sorted(records, key=lambda r: (setting(r), r['seed'], r['_from'])):
        memory = '–' if rec['method'] in REFERENCES else str(rec['memory_size'])
        time_s = f'{rec["time_s"]:.0f}' if 'time_s' in rec else '–'
        source = f' {names[rec["_from"]]} |' if names else ''
        rows.append(f'| {setting(rec)} | {rec["seed"]} | {rec["method"]} | {memory} | {100 * rec["mf1"]:.2f} | '
                    f'{100 * rec["forgetting"]:.2f} | {time_s} | {rec.get("git", "–")} |{source}')
    head = '| setting | seed | method | M | mF1 (%) | F (%) | time_s | commit |'
    rule = '|---|---:|---|---:|---:|---:|---:|---|'
    if names:
        head, rule = head + ' from |', rule + '---|'
    return '\n'.join([head, rule, *rows]) + '\n'


# ==== the embedded benchmark's own checks (--benchmark) ====

# Protocol v2's design targets (DESIGN.md, The synthetic world): what a world must give before its tables can
# rank methods. Measured at M = 500, the paper's main budget; max F1 and mF1 in %.
BENCHMARK_M = 500
SCAN_CONTEXT_RANGE = (35.0, 90.0)  # a training-free descriptor neither fails nor solves an environment
JOINT_MIN = 70.0                   # every environment is learnable (the joint upper bound's mF1)
FINETUNE_F_MIN = 10.0              # sequential training interferes: fine-tuning forgets this much (F, %)
STREAM_PAIRS_MIN = 1000            # M = 1000 (500 pairs) fills at least twice over
SEED_STD_MAX = 2.0                 # OCLPlace's and ER's std of mF1 (paper: 1.89 and 1.92)
SEEDS_NEEDED = 5                   # seeds the fine-tuning F check and the two seed-noise checks ask for


def benchmark(records: list[dict]) -> str:
    """Markdown: per environment, the rows that tell what the benchmark measures (Scan Context, the offline
    model, joint, fine-tuning's own-step and last-step F1, the online stream's pairs), then each design target
    with what the records give and whether it is met. A check that needs runs the records lack says so."""
    reported = table2_runs(records)

    def cell(method: str, m: int | None = None) -> list[dict]:
        return one_per_seed([r for r in reported if r['method'] == method and (m is None or r['memory_size'] == m)],
                            f'{method} at M = {m}' if m is not None else method,
                            REFERENCE_FREE if method in REFERENCES else ())

    orders = {tuple(r['envs']): r for r in records}
    if len(orders) > 1:
        a, b = list(orders.values())[:2]
        raise RecordError(f'--benchmark: the runs have different environments ({a["_dir"]}: {a["envs"]}, '
                          f'{b["_dir"]}: {b["envs"]})')
    sc, offline, joint, ft = cell('scan_context'), cell('source_only'), cell('joint'), cell('finetune', BENCHMARK_M)
    envs = records[0]['envs']

    def last(runs: list[dict]) -> np.ndarray | None:
        """(T,) max F1 (%) on each environment after the last step, mean over the seeds."""
        return 100 * np.array([r['f1'][-1] for r in runs]).mean(0) if runs else None
    sc_f1, off_f1, joint_f1 = last(sc), last(offline), last(joint)
    # pairs an online method formed from each stream (the reference rows count none: they do not stream)
    pairs = next(({e['env']: e['pairs_formed'] for e in r['mechanisms']} for r in records
                  if r.get('mechanisms') and r['method'] not in REFERENCES), {})
    ft_f1 = 100 * np.array([r['f1'] for r in ft]).mean(0) if ft else None  # (T, T)
    # intervals of the first seed's last step: Scan Context and the offline model learn nothing online, so
    # every seed has the same F1 and the same interval
    ci = f1_ci95(sc[0]) if sc else None
    off_ci = f1_ci95(offline[0]) if offline else None

    def num(v) -> str:
        return '–' if v is None else f'{v:.1f}'
    header = ['environment', 'Scan Context', 'offline model', 'joint', f'fine-tuning, own step → last (M = '
              f'{BENCHMARK_M})', 'online stream pairs']
    lines = ['| ' + ' | '.join(header) + ' |', '|---|' + '---:|' * (len(header) - 1)]
    for j, env in enumerate(envs):
        sc_cell = num(None if sc_f1 is None else sc_f1[j])
        if ci is not None:
            sc_cell += f' ({100 * ci[-1][j][0]:.1f}-{100 * ci[-1][j][1]:.1f})'
        ft_cell = '–' if ft_f1 is None else f'{ft_f1[j, j]:.1f} → {ft_f1[-1, j]:.1f}'
        lines.append(f'| {env} | {sc_cell} | {num(None if off_f1 is None else off_f1[j])} | '
                     f'{num(None if joint_f1 is None else joint_f1[j])} | {ft_cell} | {pairs.get(env, "–")} |')

    def spread(runs: list[dict], key: str) -> str:
        v = 100 * np.array([r[key] for r in runs])
        return f'{v.mean():.2f}' + (f' ± {v.std(ddof=1):.2f}' if len(v) > 1 else '') + \
            f' ({len(v)} seed{"s" * (len(v) > 1)})'

    def seeded(met: bool, n: int) -> bool | str:
        """A seed-count target: met or not by the seeds there are, and how many of SEEDS_NEEDED that is."""
        return met if n >= SEEDS_NEEDED else f'{"✓" if met else "✗"} by {n} of {SEEDS_NEEDED} seeds'
    checks = []  # (target, measured, met: True / False / None = no runs to tell / str = too few seeds)
    lo, hi = SCAN_CONTEXT_RANGE
    if sc_f1 is not None:
        out = [f'{e} {v:.1f}' for e, v in zip(envs, sc_f1) if not lo <= v <= hi]
        checks.append((f'Scan Context within {lo:.0f}-{hi:.0f} on every environment',
                       f'{sc_f1.min():.1f}-{sc_f1.max():.1f}' + (f'; outside: {", ".join(out)}' if out else ''),
                       not out))
    else:
        checks.append((f'Scan Context within {lo:.0f}-{hi:.0f} on every environment', 'no Scan Context run', None))
    if sc_f1 is not None and off_f1 is not None:
        def with_ci(v: float, interval: list | None) -> str:
            return f'{v:.1f}' + ('' if interval is None else f' ({100 * interval[-1][0][0]:.1f}-'
                                                             f'{100 * interval[-1][0][1]:.1f})')
        overlap = ci is not None and off_ci is not None and \
            off_ci[-1][0][0] <= ci[-1][0][1] and ci[-1][0][0] <= off_ci[-1][0][1]
        above = bool(off_f1[0] > sc_f1[0])
        # overlapping intervals resolve nothing either way: the means alone decide, and the cell says so
        checks.append((f'offline model above Scan Context on {envs[0]}',
                       f'{with_ci(off_f1[0], off_ci)} against {with_ci(sc_f1[0], ci)}'
                       + ('; the 95 % intervals overlap' if overlap else ''),
                       f'{"✓" if above else "✗"} by the means only' if overlap else above))
    else:
        checks.append(('offline model above Scan Context on the first environment',
                       'needs source-only and Scan Context runs', None))
    checks.append((f'joint mF1 ≥ {JOINT_MIN:.0f}', spread(joint, 'mf1') if joint else 'no joint run',
                   bool(np.mean([r['mf1'] for r in joint]) * 100 >= JOINT_MIN) if joint else None))
    if ft:
        f = 100 * np.mean([r['forgetting'] for r in ft])
        checks.append((f'fine-tuning F ≥ {FINETUNE_F_MIN:.0f} at M = {BENCHMARK_M}, {SEEDS_NEEDED} seeds',
                       spread(ft, 'forgetting'), seeded(bool(f >= FINETUNE_F_MIN), len(ft))))
        checks.append((f"fine-tuning's F1 on {envs[0]} falls after the later environments",
                       f'{ft_f1[0, 0]:.1f} after step 0, {ft_f1[1:, 0].min():.1f} at its lowest, {ft_f1[-1, 0]:.1f}'
                       ' at the end', bool(ft_f1[-1, 0] < ft_f1[0, 0])))
    else:
        checks.append((f'fine-tuning F ≥ {FINETUNE_F_MIN:.0f} at M = {BENCHMARK_M}, {SEEDS_NEEDED} seeds',
                       'no fine-tuning run', None))
        checks.append((f"fine-tuning's F1 on {envs[0]} falls after the later environments", 'no fine-tuning run',
                       None))
    online = [pairs[e] for e in envs[1:] if e in pairs]
    checks.append((f'every online stream ≥ {STREAM_PAIRS_MIN} pairs',
                   f'{min(online)}-{max(online)}' if online else 'no run records its mechanisms',
                   bool(min(online) >= STREAM_PAIRS_MIN) if len(online) == len(envs) - 1 and online else None))
    for method, label in (('oclplace', 'OCLPlace'), ('er', 'ER')):
        runs = cell(method, BENCHMARK_M)
        std = 100 * np.std([r['mf1'] for r in runs], ddof=1) if len(runs) > 1 else None
        checks.append((f'{label} std of mF1 ≤ {SEED_STD_MAX:.1f} at M = {BENCHMARK_M}, {SEEDS_NEEDED} seeds',
                       spread(runs, 'mf1') if runs else f'no {label} run',
                       None if std is None else seeded(bool(std <= SEED_STD_MAX), len(runs))))
    mark = bench_report.MARK  # met, missed, nothing to tell
    lines += ['', '| target | measured | met |', '|---|---|---|']
    lines += [f'| {t} | {m} | {ok if isinstance(ok, str) else mark[ok]} |' for t, m, ok in checks]
    return '\n'.join(lines) + '\n'


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('roots', nargs='*', type=Path, help='folders searched recursively for finished runs, '
                                                       'e.g. runs/table2 runs/table3 (or just runs), or '
                                                       'collect.py record files')
    p.add_argument('--table', choices=('2', '3', 'all'), default='all', help='which table(s) (default: all)')
    p.add_argument('--latex', action='store_true', help='booktabs LaTeX instead of Markdown')
    p.add_argument('--paper', action='store_true',
                   help="add the paper's numbers beside ours (Table III's: at M = 500 only, the paper's setting)")
    p.add_argument('--ablation-memory', type=int, default=500,
                   help='memory size M of the Table III runs (default: 500, the paper setting)')
    p.add_argument('--mechanisms', action='store_true',
                   help='print what each mechanism did per run (results.json "mechanisms") instead of the tables')
    p.add_argument('--steps', action='store_true',
                   help='print F1 on each environment after each step per setting, instead of the tables')
    p.add_argument('--cost', action='store_true',
                   help='print the run time of each setting (time_s over its seeds) and the total instead of the '
                        'tables')
    p.add_argument('--runs', action='store_true',
                   help="print every run's mF1, F, run time and commit, a row each (and which record or folder "
                        'it comes from, where there are several), instead of the tables')
    p.add_argument('--benchmark', action='store_true',
                   help="check the embedded benchmark's design targets (Scan Context's range, the offline and "
                        'joint rows, fine-tuning\'s forgetting, stream length, seed noise) instead of the tables')
    p.add_argument('--only', nargs='+', metavar='SETTING',
                   help='with --steps, --mechanisms, --cost or --runs: only these settings (the folder above a seed '
                        "folder s<N>, or a run folder of its own; shell-style patterns, e.g. 'oclplace*' er_m500)")
    p.add_argument('--seeds', nargs='+', type=int, metavar='SEED',
                   help="only the runs of these seeds, e.g. --cost --seeds 0 1 2 for make quick's runs of a "
                        'record that also holds later seeds')
    p.add_argument('--slam', action='store_true',
                   help="the roots are slam_demo.py results.json files: print each one's closure scores, "
                        'latency and learning lag instead of the tables')
    p.add_argument('--world', action='store_true',
                   help="the roots are records of prepare.py --stats --out: print each one's revisit structure "
                        'and stream pairs per environment instead of the tables')
    p.add_argument('--bench', action='store_true',
                   help="the roots are bench.py reports (bench.json): print each one's performance targets, "
                        'measured, instead of the tables')
    p.add_argument('--out', type=Path, help='also write the tables to this file (atomically: a failed run '
                                            'leaves an older file as it was)')
    p.add_argument('--docs', nargs='+', type=Path, metavar='FILE',
                   help='regenerate the marked tables of these Markdown files instead (module docstring)')
    p.add_argument('--check', action='store_true', help='with --docs: only report blocks that are out of date')
    return p


def given_flags(args: argparse.Namespace, names: tuple[str, ...]) -> list[str]:
    """The options among `names` (argparse dests) set away from their defaults, as '--option' words."""
    defaults = get_args_parser()
    return [f'--{n.replace("_", "-")}' for n in names if getattr(args, n) != defaults.get_default(n)]


# Options whose roots are files other than run records: what each prints, and how, one Markdown text per file.
FILE_REPORTS = {
    'slam': ('the SLAM demo report', lambda path: slam_report.markdown(slam_report.load(path))),
    'world': ('the revisit structure', lambda path: format_stats(load_stats(path)) + '\n'),
    'bench': ('the performance summary', lambda path: bench_report.summary(bench_report.load(path), str(path))),
}


def render(args: argparse.Namespace) -> str:
    """The text that `tables.py` prints for parsed arguments (every mode but --docs)."""
    if not args.roots:
        raise RecordError('give run folders or record files (or --docs FILE ...)')
    mode = next((m for m in FILE_REPORTS if getattr(args, m)), None)  # roots that are files of another kind
    missing = [str(r) for r in args.roots if not r.exists()]  # run folders or collect.py record files
    if missing:
        raise RecordError(f'{"file" if mode else "run folder"} not found: {", ".join(missing)}')
    if mode:
        what, report = FILE_REPORTS[mode]
        others = [f for f in given_flags(args, ('table', 'latex', 'paper', 'ablation_memory', 'mechanisms', 'steps',
                                               'only', 'seeds', 'benchmark', 'cost', 'runs', *FILE_REPORTS))
                  if f != f'--{mode}']
        if others:
            raise RecordError(f'--{mode} prints {what} only; drop {", ".join(others)}')
        return '\n'.join(report(path) for path in args.roots)
    records = load_records(args.roots)
    if not records:
        raise RecordError(f'no finished runs (results.json next to done) under {", ".join(map(str, args.roots))}')
    reports = [f'--{f}' for f in ('benchmark', 'cost', 'mechanisms', 'runs', 'steps') if getattr(args, f)]
    if len(reports) > 1:
        raise RecordError(f'{" and ".join(reports)} each print a report of their own: give one')
    if reports and args.latex:
        raise RecordError(f'{reports[0]} prints Markdown only: drop --latex')
    table_flags = given_flags(args, ('table', 'paper', 'ablation_memory'))
    if reports and table_flags:
        raise RecordError(f'{reports[0]} prints no Table II or III: drop {", ".join(table_flags)}')
    if args.seeds:
        records = only_seeds(records, args.seeds)
    if args.only:
        if not (args.mechanisms or args.steps or args.cost or args.runs):
            raise RecordError('--only works with --steps, --mechanisms, --cost or --runs')
        records = only(records, args.only)
    if args.cost:
        return cost(records)
    if args.runs:
        return per_run(records)
    if args.benchmark:
        other = sorted({r['protocol'] for r in records} - {'synthetic'})
        if other:
            raise RecordError(f'--benchmark checks the embedded world\'s design targets: only synthetic runs, '
                              f'not {", ".join(other)}')
        return benchmark(records)
    if args.mechanisms or args.steps:
        text = mechanisms(records) if args.mechanisms else steps(records)
        if not text:  # only --mechanisms can find nothing to print
            raise RecordError('none of the finished runs records its mechanisms (runs before the counters)')
        return text
    note = beyond_paper_note(records, 'Tables II and III')
    if note:  # not silently: a variant's runs would otherwise look lost
        print(note, file=sys.stderr)
    tables = []
    for protocol in sorted({r['protocol'] for r in records}):
        recs = [r for r in records if r['protocol'] == protocol]
        if args.table in ('2', 'all'):
            tables.append(table2(recs, protocol, args.paper))
        if args.table in ('3', 'all'):
            tables.append(table3(recs, protocol, args.paper, args.ablation_memory))
    tables = [t for t in tables if t is not None]
    if not tables:
        which = {'2': 'Table II', '3': 'Table III', 'all': 'Table II or III'}[args.table]
        raise RecordError(f'none of the {len(records)} finished runs belongs to {which}')
    return '\n'.join((latex if args.latex else markdown)(t) for t in tables)


# A generated block: its opening line names the arguments, the body runs up to the closing line.
DOC_BLOCK = re.compile(r'^<!-- tables\.py (?P<args>.+?) -->\n(?P<body>.*?)^<!-- end tables\.py -->$', re.M | re.S)
MARKER = re.compile(r'^<!-- (?:end )?tables\.py.*$', re.M)  # any line that looks like an opening or closing one


def doc_blocks(path: Path, text: str) -> list[re.Match]:
    """The generated blocks of a file, after checking that its marker lines pair up (opening, closing,
    opening, ...): a block without its closing line would otherwise run on to the next block's and take the
    prose between them, or be skipped by --check. RecordError names the file and line."""
    expect_open = True
    for m in MARKER.finditer(text):
        line = text.count('\n', 0, m.start()) + 1
        is_open, is_close = bool(re.fullmatch(r'<!-- tables\.py .+? -->', m[0])), m[0] == '<!-- end tables.py -->'
        if not (is_open or is_close):
            raise RecordError(f'{path}:{line}: not a tables.py marker line: {m[0]!r} (a block opens with '
                              "'<!-- tables.py ARGS -->' and closes with '<!-- end tables.py -->')")
        if is_open != expect_open:
            raise RecordError(f'{path}:{line}: ' + ('a block opens before the one above is closed' if is_open
                                                    else 'a closing line without its opening line'))
        expect_open = not expect_open
    if not expect_open:
        raise RecordError(f'{path}: its last block has no closing line \'<!-- end tables.py -->\'')
    return list(DOC_BLOCK.finditer(text))


def refresh_docs(paths: list[Path], check: bool) -> list[str]:
    """Regenerate (or with check, compare) every marked block of each file; returns 'file:line' of each block
    that was out of date. A file is rewritten atomically, and only when a block changed."""
    stale = []
    for path in paths:
        text = path.read_text()

        def regenerate(m: re.Match) -> str:
            line = text.count('\n', 0, m.start()) + 1
            try:
                args = get_args_parser().parse_args(shlex.split(m['args']))
            except SystemExit:  # argparse has printed why
                raise RecordError(f'{path}:{line}: bad tables.py arguments {m["args"]!r}') from None
            if args.docs or args.out:
                raise RecordError(f'{path}:{line}: a docs block cannot use --docs or --out')
            args.roots = [path.parent / r for r in args.roots]
            try:
                body = render(args)
            except RecordError as e:
                raise RecordError(f'{path}:{line}: {e}') from None
            body = body.rstrip('\n') + '\n\n'  # a blank line ends the last table before the closing line
            if body != m['body']:
                stale.append(f'{path}:{line}')
            return m[0][:m.start('body') - m.start()] + body + '<!-- end tables.py -->'

        doc_blocks(path, text)  # the markers pair up, so each block below ends at its own closing line
        new = DOC_BLOCK.sub(regenerate, text)
        if not check and new != text:
            atomic_write_text(path, new)
    return stale


# A quoted result in the prose: a number with a decimal point (mF1 72.30, F -0.66, F1 88.9), with its '± std'
# where one follows (so a stale std fails too), unless a unit ends it or the list it heads (a time, size or
# angle measured outside the records: '5.3 / 8.6 ms', '15.0 → 5.8 ms', '0-4.9 m'). A setting's value or a
# version goes in inline code (`tau_hard = 0.15`, `numpy < 2.3`), which is skipped.
UNIT = r'(?:(?:s|ms|min|h|m|mm|km|kB|KiB|MB|MiB|GB|GiB|GFLOPs?|GMAC)\b|[×°])'  # not %: results are percentages
QUOTE = re.compile(r'(?<![\w.,])(-?\d+\.\d+(?: ± \d+\.\d+)?)(?!\w)(?!\.\d)'
                   rf'(?!(?:\s?(?:/|→|-|–)\s?-?\d+(?:\.\d+)?)*\s?{UNIT})')
PRINTED = re.compile(r'(?<![\w.])-?\d+\.\d+(?: ± \d+\.\d+)?')  # a block's numbers, alone and with their std
FENCE = re.compile(r'^[ \t]*(`{3,}|~{3,})[^\n]*\n.*?^[ \t]*\1[ \t]*$', re.S | re.M)  # fenced code, indented too
INLINE_CODE = re.compile(r'`(?:[^`\n]|\n(?![ \t]*\n))*`')  # may wrap onto the next line, not across a paragraph


def _blank(m: re.Match) -> str:
    """The match as spaces, its line breaks kept: later matches keep their line numbers."""
    return re.sub(r'[^\n]', ' ', m[0])


def typed_in(paths: list[Path]) -> list[str]:
    """'file:line: N' for each result quoted in a file's prose (QUOTE, outside its generated blocks, fenced
    code and inline code) that no generated block of the same file prints: typed in by hand, or left stale by
    a new record. A net, not a proof: a quote is matched by its text anywhere in the file's blocks, and
    integers are not checked."""
    found = []
    for path in paths:
        text = path.read_text()
        printed = set()
        for m in doc_blocks(path, text):
            for n in PRINTED.findall(m['body']):
                printed |= {n, *n.split(' ± ')}  # '72.30 ± 0.93', and 72.30 and 0.93 quoted alone
        prose = INLINE_CODE.sub(_blank, FENCE.sub(_blank, DOC_BLOCK.sub(_blank, text)))
        for m in QUOTE.finditer(prose):
            if m[1] not in printed:
                line = prose.count('\n', 0, m.start()) + 1
                found.append(f'{path}:{line}: {m[1]}')
    return found


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    if args.out:
        check_out_file(args.out)
    if args.check and not args.docs:
        raise RecordError('--check compares docs blocks: give --docs FILE ...')
    if args.docs:
        stale = refresh_docs(args.docs, args.check)
        verb = 'out of date' if args.check else 'regenerated'
        print('\n'.join(f'{where}: {verb}' for where in stale) or 'every docs block is up to date')
        quotes = typed_in(args.docs)  # after refresh_docs: a regenerated block may leave a quote stale
        for where in quotes:
            print(f'{where} is quoted in the prose but printed by no tables.py block of the file')
        return 1 if (args.check and stale) or quotes else 0
    text = render(args)
    if args.out:
        atomic_write_text(args.out, text)
    print(text, end='')
    return 0

if __name__ == '__main__':
    try:
        sys.exit(main())
    except (ValueError, OSError) as e:  # RecordError is a ValueError; OSError: a file that cannot be written
        sys.exit(f'error: {e}')
