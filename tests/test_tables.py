"""tables.py on the committed fake runs in tests/fixtures/runs (hand-made F1 matrices, 2 seeds per cell)."""
import json
import math
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

import collect
import metrics
import tables

FIXTURES = Path(__file__).parent / 'fixtures'
RUNS = FIXTURES / 'runs'


def test_table2_markdown_matches_golden(capsys):
    assert tables.main([str(RUNS / 'table2'), '--table', '2']) == 0
    assert capsys.readouterr().out == (FIXTURES / 'golden_table2.md').read_text()


def test_only_finished_runs_are_read():
    dirs = {Path(r['_dir']).relative_to(RUNS).as_posix() for r in tables.load_records([RUNS])}
    assert 'table2/er_m100/s1' in dirs
    assert 'table2/er_m100/s2' not in dirs  # results.json without `done`
    assert len(dirs) == 18  # 9 cells x 2 seeds


def test_table2_cell_is_mean_and_sample_std_over_seeds():
    # ER, M = 100: last rows [.80 .70 .90] and [.84 .72 .90] -> mF1 80 and 82 %; forgetting
    # (max(.85, .82) - .80 + .75 - .70) / 2 = 5 % and (.86 - .84 + .78 - .72) / 2 = 4 %.
    table = tables.table2(tables.load_records([RUNS / 'table2']), 'synthetic', with_paper=False)
    assert [labels[0] for labels, _ in table.rows] == ['Source-only', 'Fine-tuning', 'ER', 'OCLPlace']  # paper order
    assert [(c.group, c.label) for c in table.columns][:2] == [('M = 100', 'mF1 (%) ↑'), ('M = 100', 'F (%) ↓')]
    mf1, forget = table.rows[2][1][:2]
    assert (mf1.mean, mf1.std, mf1.n) == pytest.approx((81.0, 2 ** 0.5, 2))
    assert (forget.mean, forget.std) == pytest.approx((4.5, 0.5 ** 0.5))


def test_best_is_max_mf1_and_min_forgetting_with_ties():
    table = tables.table2(tables.load_records([RUNS / 'table2']), 'synthetic', with_paper=False)
    # M = 200: ER and OCLPlace both reach 83.50 % mF1; ER forgets least (2.00 % vs 3.00 and 23.25).
    assert tables.best(table) == [82.67, 1.5, 83.5, 2.0]
    md = tables.markdown(table)
    assert md.count('**83.50 ± 0.71**') == 2 and '**2.00 ± 0.71**' in md and '**3.00' not in md


def test_paper_numbers_sit_beside_ours():
    table = tables.table2(tables.load_records([RUNS / 'table2']), 'synthetic', with_paper=True)
    assert [c.label for c in table.columns[:4]] == ['mF1 (%) ↑', 'paper', 'F (%) ↓', 'paper']
    er = table.rows[2][1]
    assert (er[1].mean, er[1].std, er[3].mean, er[3].std) == (74.91, 4.39, 5.64, 1.99)  # paper, ER, M = 100
    assert (er[5].mean, er[7].mean) == (79.38, 2.62)  # paper, ER, M = 200


def test_table3_rows_follow_the_ablation_switches():
    table = tables.table3(tables.load_records([RUNS]), 'synthetic', with_paper=False, memory_size=500)
    assert [labels for labels, _ in table.rows] == [['[a]', False, False, False], ['[d]', True, True, True]]
    # [a]: last rows [.70 .74 .88] and [.74 .76 .90] -> mF1 (77.33 + 80) / 2.
    assert table.rows[0][1][0].mean == pytest.approx((232 / 3 + 80) / 2)


def test_table3_has_the_papers_numbers_only_at_the_papers_m():
    runs = tables.load_records([RUNS])
    with_paper = tables.table3(runs, 'synthetic', with_paper=True, memory_size=500)
    assert [c.label for c in with_paper.columns] == ['mF1 (%) ↑', 'paper', 'F (%) ↓', 'paper']
    for rec in runs:  # the same runs as if at M = 100: the paper's M = 500 numbers would not compare
        rec['memory_size'] = rec['config']['memory']['size'] = 100
    other = tables.table3(runs, 'synthetic', with_paper=True, memory_size=100)
    assert [c.label for c in other.columns] == ['mF1 (%) ↑', 'F (%) ↓'] and 'M = 100' in other.title


def test_latex_is_booktabs_with_bold_best():
    tex = tables.latex(tables.table3(tables.load_records([RUNS]), 'synthetic', False, 500))
    lines = tex.splitlines()
    assert lines[1] == '\\begin{tabular}{llllcc}' and lines[-4:-1] == ['\\bottomrule', '\\end{tabular}',
                                                                     '\\par\\smallskip']
    # the caption's note as a paragraph under the table (a cell would not wrap), escaped: L_t, {t..T-1}, %
    note = lines[-1]
    assert note.startswith('{\\footnotesize mean $\\pm$ std over 2 seeds per cell; ') and note.endswith('\\par}')
    assert '95 \\%' in note and 'L\\_t = \\{t..T-1\\}' in note and '$^\\dagger$' in note
    assert '\\toprule' in lines and '\\midrule' in lines
    assert lines[5].startswith('{[a]} & $\\times$') and '$78.67 \\pm 1.89^\\dagger$' in lines[5]
    assert lines[6].count('\\mathbf') == 2  # [d] is best in both columns


def test_malformed_record_names_the_file(tmp_path):
    run = tmp_path / 'x' / 's0'
    shutil.copytree(RUNS / 'table2' / 'er_m100' / 's0', run)
    rec = json.loads((run / 'results.json').read_text())
    (run / 'results.json').write_text(json.dumps({k: v for k, v in rec.items() if k != 'mf1'}))
    with pytest.raises(tables.RecordError, match=r'x/s0/results.json: missing keys \[.mf1.\]'):
        tables.load_records([tmp_path])
    for key, value in (('mf1', 'x'), ('f1', 'oops'), ('f1', [[0.5, 0.4]]), ('f1', []), ('seed', True),
                       ('method', 3), ('mf1', math.nan), ('forgetting', math.inf)):  # NaN: no best, nothing bold
        (run / 'results.json').write_text(json.dumps({**rec, key: value}))
        with pytest.raises(tables.RecordError, match=rf"x/s0/results.json: key '{key}' has a value of the wrong type"):
            tables.load_records([tmp_path])
    for key in ('mf1', 'forgetting'):  # a hand-edited number: not what the record's own F1 matrix gives
        (run / 'results.json').write_text(json.dumps({**rec, key: rec[key] + 0.001}))
        with pytest.raises(tables.RecordError, match=rf"x/s0/results.json: key '{key}' is .*, but its F1 matrix gives"):
            tables.load_records([tmp_path])
    (run / 'results.json').write_bytes(b'\xff\xfe not text')
    with pytest.raises(tables.RecordError, match=r'x/s0/results.json: not a results object'):
        tables.load_records([tmp_path])
    (tmp_path / 'bin.json').write_bytes(b'\xff\xfe')
    with pytest.raises(tables.RecordError, match=r'bin.json: not a record file of collect.py'):
        tables.load_records([tmp_path / 'bin.json'])
    (run / 'results.json').write_text(json.dumps(rec))
    collect.main([str(tmp_path), '--out', str(tmp_path / 'rec.json')])
    data = json.loads((tmp_path / 'rec.json').read_text())
    del data['records'][0]['forgetting']  # every report reads it: named here, not a KeyError later
    (tmp_path / 'rec.json').write_text(json.dumps(data))
    with pytest.raises(tables.RecordError, match=r"rec.json: records miss keys \['forgetting'\]"):
        tables.load_records([tmp_path / 'rec.json'])
    data['records'][0].update(forgetting=rec['forgetting'], mf1=0.9)  # a committed record edited by hand
    (tmp_path / 'rec.json').write_text(json.dumps(data))
    with pytest.raises(tables.RecordError, match=r"rec.json: run x/s0: key 'mf1' is 0.900000, but its F1 matrix gives 0.800000"):
        tables.load_records([tmp_path / 'rec.json'])


def test_a_seed_counts_once_per_cell(tmp_path):
    for name in ('a', 'b'):
        shutil.copytree(RUNS / 'table2' / 'er_m100', tmp_path / name / 'er_m100')
    table = tables.table2(tables.load_records([tmp_path]), 'synthetic', with_paper=False)
    assert table.rows[0][1][0].n == 2


def test_out_writes_the_printed_tables_and_a_failed_run_keeps_the_old_file(tmp_path, capsys):
    out = tmp_path / 'tables.tex'
    assert tables.main([str(RUNS / 'table2'), '--table', '2', '--latex', '--out', str(out)]) == 0
    assert out.read_text() == capsys.readouterr().out and '\\toprule' in out.read_text()
    (tmp_path / 'empty').mkdir()
    with pytest.raises(tables.RecordError, match='no finished runs'):
        tables.main([str(tmp_path / 'empty'), '--latex', '--out', str(out)])
    assert out.read_text().startswith('% Table II')  # untouched by the failed run
    with pytest.raises(ValueError, match=r'--out .*tables\.tex is a file, not a folder'):
        tables.main([str(RUNS / 'table2'), '--out', str(out / 'x.md')])


def test_missing_run_folder_is_named(tmp_path):
    with pytest.raises(tables.RecordError, match=f'run folder not found: {tmp_path / "nope"}'):
        tables.main([str(tmp_path / 'nope')])


DEMO = FIXTURES / 'demo_runs'  # 4 finished runs of the first protocol: source_only, finetune, er, oclplace; seed 0


def test_one_seed_per_cell_gives_a_table_without_std():
    md = tables.markdown(tables.table2(tables.load_records([DEMO]), 'synthetic', with_paper=False))
    assert '(one seed per cell, so no std; best per column in bold; F: Eq. 22' in md and 'seeds' not in md
    assert md.splitlines()[4:] == ['| Source-only | 30.00 | 0.00 |', '| Fine-tuning | 42.50 | 15.00 |',
                                   '| ER | 58.33 | 6.00 |', '| OCLPlace | **59.17** | **3.00** |']


def test_standalone_run_folders_are_their_own_settings_and_offline_models_are_skipped(tmp_path, capsys):
    """runs/<method> of `run_ocl.py run_dir=runs/<method>` (as make demo writes them) is a setting of its own,
    not one 'runs' setting whose seeds collide; train_offline.py's folder (runs/pretrain) holds no online run."""
    shutil.copytree(DEMO, tmp_path / 'runs')
    (tmp_path / 'runs' / 'pretrain').mkdir()
    (tmp_path / 'runs' / 'pretrain' / 'results.json').write_text(json.dumps({'script': 'train_offline.py',
                                                                           'epochs': []}))
    (tmp_path / 'runs' / 'pretrain' / 'done').write_text('ok\n')
    records = tables.load_records([tmp_path / 'runs'])
    assert sorted(tables.setting(r) for r in records) == ['er', 'finetune', 'oclplace', 'source_only']
    assert f"skipped 1 offline-training folder(s) (train_offline.py): {tmp_path / 'runs' / 'pretrain'}" \
        in capsys.readouterr().err
    assert tables.main([str(tmp_path / 'runs'), '--runs']) == 0
    rows = [line.split(' | ')[:3] for line in capsys.readouterr().out.splitlines() if line.startswith('| ')][1:]
    assert sorted(rows) == [['| er', '0', 'er'], ['| finetune', '0', 'finetune'], ['| oclplace', '0', 'oclplace'],
                            ['| source_only', '0', 'source_only']]
    assert tables.setting({'run': 'table2_cpu/er_m500/s3'}) == 'er_m500'  # a sweep's seed folder: its parent


def test_source_only_is_a_reference_row_under_every_m_and_never_bold():
    table = tables.table2(tables.load_records([RUNS / 'table2']), 'synthetic', with_paper=True)
    source = table.rows[0][1]
    assert table.references == 1 and [c.mean if c else None for c in source[1::2]] == [None] * 4  # no paper row
    assert source[0].mean == source[4].mean == pytest.approx(44.33, abs=0.01)  # M = 100 and M = 200
    assert '**0.00' not in tables.markdown(table)  # F = 0 of a model that never learns is not "best"


def test_a_reference_row_is_never_bold_even_where_it_ties_the_best(tmp_path):
    # Source-only's F is 0.00; a ranked method whose F also rounds to 0.00 is bold, the reference row is not.
    shutil.copytree(RUNS / 'table2', tmp_path / 'runs')
    for path in (tmp_path / 'runs').glob('*/s*/results.json'):
        rec = json.loads(path.read_text())
        if rec['method'] == 'er':  # every step scores the last one's F1, but roads 0.002 % lower at the end
            rows = [list(rec['f1'][-1]) for _ in rec['f1']]
            rows[-1][0] -= (len(rows) - 1) * 1e-5  # F = 1e-5 (one of the T - 1 environments it averages)
            path.write_text(json.dumps(derived({**rec, 'f1': rows})))
    table = tables.table2(tables.load_records([tmp_path / 'runs']), 'synthetic', with_paper=False)
    rows = {line.split(' | ')[0]: line for line in tables.markdown(table).splitlines() if line.startswith('| ')}
    assert '**' not in rows['| Source-only'] and '0.00 ± 0.00' in rows['| Source-only']
    assert '**0.00 ± 0.00**' in rows['| ER']
    (source,) = [line for line in tables.latex(table).splitlines() if line.startswith('Source-only')]
    assert '\\mathbf' not in source and '$0.00 \\pm 0.00$' in source


def test_one_row_table_has_nothing_bold():
    table = tables.table3(tables.load_records([DEMO]), 'synthetic', with_paper=False, memory_size=500)
    assert len(table.rows) == 1 and tables.best(table) == [None, None]
    assert '**' not in tables.markdown(table).split('\n', 1)[1] and 'bold' not in tables.markdown(table)
    assert '\\mathbf' not in tables.latex(table)


def test_mechanisms_sum_each_runs_counters_over_its_environments(tmp_path, capsys):
    run = tmp_path / 'oclplace_m500' / 's3'
    shutil.copytree(RUNS / 'table2' / 'er_m100' / 's0', run)
    rec = json.loads((run / 'results.json').read_text())
    envs = [{'env': 'a', 'frames': 10, 'anchors': 8, 'positives_loop': 2, 'positives_partner': 6, 'negatives': 24,
             'anchors_with_k_negatives': 8, 'pairs_pruned': 1},
            {'env': 'b', 'frames': 5, 'anchors': 8, 'positives_loop': 6, 'positives_partner': 2, 'negatives': 20,
             'anchors_with_k_negatives': 4, 'pairs_pruned': 0}]
    (run / 'results.json').write_text(json.dumps({**rec, 'seed': 3, 'mechanisms': envs}))
    assert tables.main([str(tmp_path), '--mechanisms']) == 0
    assert 'A-GEM projected' not in capsys.readouterr().out  # no A-GEM run, no column
    agem = tmp_path / 'agem_m500' / 's0'  # A-GEM also counts its reference and projected steps
    shutil.copytree(RUNS / 'table2' / 'er_m100' / 's0', agem)
    steps = [{'env': 'a', 'reference_steps': 10, 'projected_steps': 1}, {'env': 'b', 'reference_steps': 10,
                                                                          'projected_steps': 4}]
    (agem / 'results.json').write_text(json.dumps({**rec, 'seed': 0, 'mechanisms': steps}))
    assert tables.main([str(tmp_path), '--mechanisms']) == 0
    header, _, *rows = capsys.readouterr().out.strip().splitlines()
    cells = {}
    for row in rows:
        row = dict(zip(header.strip('| ').split(' | '), row.strip('| ').split(' | ')))
        cells[row['run']] = row
    assert cells['agem_m500']['A-GEM projected %'] == '25' and cells['oclplace_m500']['A-GEM projected %'] == '–'
    cells = cells['oclplace_m500']
    assert (cells['run'], cells['seed'], cells['frames'], cells['pairs pruned']) == ('oclplace_m500', '3', '15', '1')
    assert (cells['loop %'], cells['partner %'], cells['negatives / anchor'], cells['anchors with K %']) == \
        ('50', '50', '2.75', '75')
    with pytest.raises(tables.RecordError, match='mechanisms'):
        tables.main([str(RUNS / 'table2'), '--mechanisms'])  # runs made before the counters
    # The same run in a second record (a rerun): a 'from' column tells the two rows apart, as in --runs.
    collect.main([str(tmp_path), '--out', str(tmp_path / 'again.json'), '--only', 'oclplace_m500'])
    capsys.readouterr()
    assert tables.main([str(tmp_path), str(tmp_path / 'again.json'), '--mechanisms']) == 0
    header, _, *rows = capsys.readouterr().out.strip().splitlines()
    assert header.endswith('| A-GEM projected % | from |')
    assert [r.split(' | ')[0] + ' ' + r.split(' | ')[-1] for r in rows] == [
        f'| agem_m500 {tmp_path.name} |', f'| oclplace_m500 {tmp_path.name} |', '| oclplace_m500 again.json |']


def test_cells_the_seeds_cannot_separate_from_the_best_are_marked():
    # Welch's t-test at 95 %. M = 100 mF1: ER 81.00 ± 1.41 vs the best, OCLPlace 82.67 ± 0.94 (2 seeds each):
    # SE = sqrt(1.41^2/2 + 0.94^2/2) = 1.20, df = 1.74, t = 5.6: 6.7 > 1.67, marked. M = 100 F: ER 4.50 ± 0.71
    # vs 1.50 ± 0.71: SE 0.71, df 2, t = 4.30: 3.04 > 3.00, marked too (two standard errors, 1.41, were not).
    table = tables.table2(tables.load_records([RUNS / 'table2']), 'synthetic', with_paper=False)
    marks = tables.within_noise(table)
    er = [labels[0] for labels, _ in table.rows].index('ER')
    assert marks[er][:2] == [True, True]
    ocl = [labels[0] for labels, _ in table.rows].index('OCLPlace')
    assert marks[ocl][:2] == [False, False]  # the best itself is never marked


def test_welch_test_uses_the_t_quantile_and_one_seed_is_untested():
    S = tables.Stat
    # 5 seeds each: df = 7.0, t = 2.36. A gap of 1.01 with SE 0.50 (README's OCLPlace vs ER at M = 500) is
    # within 2.36 SE though outside 2; a gap of 2.30 is outside.
    assert tables.unresolved(S(72.30, 0.93, 5), S(71.29, 0.63, 5))
    assert not tables.unresolved(S(72.30, 0.93, 5), S(70.00, 0.63, 5))
    assert not tables.unresolved(S(83.35, 0.0, 3), S(83.34, 0.0, 3))  # identical seeds: any gap separates
    # a one-seed best leaves its column untested (None), and a one-seed cell is untested beside a tested one
    rows = [(['A'], [S(70.0, 0.0, 1)]), (['B'], [S(69.0, 1.0, 5)]), (['C'], [S(60.0, 1.0, 5)])]
    table = tables.Table('t', ['Method'], [tables.Column('mF1 (%) ↑', '', 'max')], rows)
    assert tables.within_noise(table) == [[False], [None], [None]]
    assert 'are not tested' in tables.seeds_note(table) and '(n = 1)' in tables.markdown(table)
    # Welch's df, not the pooled n_a + n_b - 2 nor min(n) - 1: their bounds would decide these the other way
    assert tables.unresolved(S(10.0, 3.0, 5), S(6.6, 0.3, 5))       # Welch 3.71 > 3.4; pooled 3.11
    assert not tables.unresolved(S(10.0, 3.0, 8), S(6.0, 0.3, 3))   # Welch 2.52 < 4.0; pooled 4.06, min-df 4.62
    assert not tables.unresolved(S(10.0, 0.0, 5), S(5.0, 1.0, 5))   # zero std on one side: df = 4, bound 1.24
    # of tied best cells, the one with the most seeds is the reference, so the column is still tested
    rows = [(['A'], [S(70.0, 0.0, 1)]), (['B'], [S(70.0, 1.0, 5)]), (['C'], [S(69.5, 1.0, 5)])]
    table = tables.Table('t', ['Method'], [tables.Column('mF1 (%) ↑', '', 'max')], rows)
    assert tables.within_noise(table) == [[False], [False], [True]]
    rows = [(['A'], [S(70.0, 1.0, 5)]), (['B'], [S(69.5, 1.0, 5)]), (['C'], [S(60.0, 0.0, 1)])]
    table = tables.Table('t', ['Method'], [tables.Column('mF1 (%) ↑', '', 'max')], rows)
    assert tables.within_noise(table) == [[False], [True], [None]]
    assert tables.markdown(table).splitlines()[4:] == ['| A | **70.00 ± 1.00** |', '| B | 69.50 ± 1.00 † |',
                                                       '| C | 60.00 (n = 1) |']


def _steps_table(text: str, name: str) -> dict[str, list[str]]:
    """The rows of one setting's --steps table: label -> cells."""
    block = text.split(f'**{name}**')[1].split('\n\n**')[0]
    rows = [line.strip('| ').split(' | ') for line in block.splitlines() if line.startswith('| ')]
    return {r[0]: r[1:] for r in rows[1:]}


def test_steps_prints_each_settings_matrix_mean_and_std_over_seeds(capsys):
    assert tables.main([str(RUNS / 'table2'), '--steps']) == 0
    text = capsys.readouterr().out
    er = _steps_table(text, 'er_m100')
    # ER, M = 100, last rows [.80 .70 .90] and [.84 .72 .90]: mean 82 / 71 / 90, sample std 2.8 / 1.4 / 0
    assert er['2 (city)'] == ['82.0 ± 2.8', '71.0 ± 1.4', '90.0 ± 0.0', '81.0 ± 1.4']
    assert '(er, M = 100, 2 seeds)' in text
    assert list(_steps_table(text, 'source_only'))[0] == 'every step'  # its model never changes


def test_steps_of_one_seed_shows_the_bootstrap_interval_and_collect_keeps_it(tmp_path, capsys):
    import collect
    run = tmp_path / 'sweep' / 'oclplace_m500' / 's0'
    shutil.copytree(RUNS / 'table2' / 'er_m100' / 's0', run)
    rec = json.loads((run / 'results.json').read_text())
    evals = [[{'env': e, 'max_f1_ci95': [0.1 * i, 0.1 * i + 0.05]} for e in range(3)] for i in range(3)]
    (run / 'results.json').write_text(json.dumps({**rec, 'method': 'oclplace', 'evaluations': evals}))
    collect.main([str(tmp_path / 'sweep'), '--out', str(tmp_path / 'record.json')])
    for source in (tmp_path / 'sweep', tmp_path / 'record.json'):  # run folders and the committed record
        capsys.readouterr()
        assert tables.main([str(source), '--steps']) == 0
        rows = _steps_table(capsys.readouterr().out, 'oclplace_m500')
        assert rows['95 % interval, last step'][:3] == ['20.0-25.0'] * 3
        assert rows['R@1, last step'] == ['85.0', '75.0', '95.0', '85.0']


REPO = Path(__file__).resolve().parent.parent


def test_docs_tables_are_what_their_committed_records_print():
    # README's, REPRODUCE's and DESIGN's numbers of ours come from results/ through tables.py (--docs), never
    # typed in.
    docs = [REPO / 'README.md', REPO / 'REPRODUCE.md', REPO / 'DESIGN.md']
    assert all(tables.DOC_BLOCK.search(d.read_text()) for d in docs)
    assert tables.refresh_docs(docs, check=True) == []
    assert tables.typed_in(docs) == []  # and their prose quotes only what the blocks print


def _close(a, b) -> bool:
    """Equal structure and integers, floats within 1e-6: the poses' last bits follow the CPU's math library."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(map(_close, a, b))
    if isinstance(a, float) or isinstance(b, float):
        return math.isclose(a, b, rel_tol=1e-6, abs_tol=1e-6)
    return a == b


def test_the_committed_world_records_match_their_configs(tmp_path):
    # A world record (prepare.py --stats --out) goes stale when the world, its evaluation rules or the pair
    # radii change; its stats_key says so, and its statistics come back from the poses alone, with no world
    # generated (the record was written from the generated world: the unwritten poses round as the files do).
    import prepare
    from utils.config import load_config, split_args
    records = sorted((REPO / 'results').glob('*_world_*.json'))
    assert records
    for path in records:
        rec = json.loads(path.read_text())
        files, overrides = split_args(rec['args'])
        cfg = load_config([REPO / f for f in files], [*overrides, f'cache_dir={tmp_path}'])
        rerun = f'python prepare.py --stats {" ".join(rec["args"])} --out results/{path.name}'
        assert prepare.stats_key(cfg) == rec['key'], f'{path.name} is stale: rerun {rerun}'
        assert _close(prepare.protocol_stats(cfg), rec['environments']), f'{path.name} is stale: rerun {rerun}'
    assert not any(tmp_path.iterdir())  # nothing generated, nothing cached


def test_docs_block_out_of_date_is_named_then_regenerated(tmp_path, capsys):
    shutil.copytree(RUNS / 'table2', tmp_path / 'runs')
    good = tables.render(tables.get_args_parser().parse_args([str(tmp_path / 'runs'), '--table', '2']))
    doc = tmp_path / 'doc.md'
    typed = good.replace('81.00', '81.50')  # a number typed in by hand
    assert typed != good
    doc.write_text(f'# Results\n\ntext\n<!-- tables.py runs --table 2 -->\n{typed}\n<!-- end tables.py -->\nafter\n')
    before = doc.read_text()
    assert tables.main(['--docs', str(doc), '--check']) == 1
    assert f'{doc}:4: out of date' in capsys.readouterr().out
    assert doc.read_text() == before  # --check writes nothing
    assert tables.main(['--docs', str(doc)]) == 0
    text = doc.read_text()
    assert text.startswith('# Results\n\ntext\n<!-- tables.py runs --table 2 -->\n') and text.endswith('after\n')
    assert good in text and '81.50' not in text
    assert tables.refresh_docs([doc], check=True) == []


def test_docs_block_with_a_missing_record_names_the_line(tmp_path):
    doc = tmp_path / 'doc.md'
    doc.write_text('a\n\n<!-- tables.py results/gone.json --steps -->\nold\n<!-- end tables.py -->\n')
    with pytest.raises(tables.RecordError, match=r'doc.md:3: run folder not found'):
        tables.refresh_docs([doc], check=False)
    assert doc.read_text().endswith('old\n<!-- end tables.py -->\n')


def test_docs_markers_must_pair_up_or_nothing_is_written(tmp_path):
    # A block without its closing line would run on to the next block's and take the prose between them;
    # a misspelt closing line would leave the block unchecked.
    shutil.copytree(RUNS / 'table2', tmp_path / 'runs')
    block = '<!-- tables.py runs --table 2 -->\nold\n'
    cases = {'open.md': (f'a\n{block}\nprose kept\n\n{block}<!-- end tables.py -->\n', 'open.md:7: a block opens '
                                                                                       'before the one above'),
             'typo.md': (f'{block}<!-- end tables.py-->\n', "typo.md:3: not a tables.py marker line"),
             'close.md': ('<!-- end tables.py -->\n', 'close.md:1: a closing line without its opening line'),
             'last.md': (f'<!-- tables.py runs --cost -->\nx\n<!-- end tables.py -->\n{block}',
                         'last.md: its last block has no closing line')}
    for name, (text, error) in cases.items():
        doc = tmp_path / name
        doc.write_text(text)
        for check in (True, False):
            with pytest.raises(tables.RecordError, match=re.escape(error)):
                tables.refresh_docs([doc], check=check)
        with pytest.raises(tables.RecordError, match=re.escape(error)):
            tables.typed_in([doc])
        assert doc.read_text() == text


def test_runs_beyond_the_paper_stay_out_of_tables_2_and_3(tmp_path, capsys):
    # An OCLPlace run with current_share > 0 (not in the paper) beside the table's runs changes no cell.
    shutil.copytree(RUNS / 'table2', tmp_path / 'table2')
    extra = tmp_path / 'table2' / 'oclplace_current_m100' / 's0'
    shutil.copytree(RUNS / 'table2' / 'oclplace_m100' / 's0', extra)
    rec = json.loads((extra / 'results.json').read_text())
    rec['config']['methods']['oclplace']['current_share'] = 0.5
    rec['f1'] = [[0.0] * len(rec['f1'])] * len(rec['f1'])
    rec = {**derived(rec), 'seed': 7}  # a new seed: one_per_seed would otherwise hide it
    (extra / 'results.json').write_text(json.dumps(rec))
    variant = tmp_path / 'table2' / 'ltm0_m100' / 's0'  # a diagnostic variant: no LTM anchors (ltm_share 0)
    shutil.copytree(extra, variant)
    rec['config']['methods']['oclplace'].update(current_share=0.0, ltm_share=0.0)
    (variant / 'results.json').write_text(json.dumps({**rec, 'seed': 8}))
    records = tables.load_records([tmp_path / 'table2'])
    assert len(records) == len(tables.load_records([RUNS / 'table2'])) + 2
    assert tables.markdown(tables.table2(records, 'synthetic', with_paper=False)) == \
        tables.markdown(tables.table2(tables.load_records([RUNS / 'table2']), 'synthetic', with_paper=False))
    assert 'oclplace_current_m100' in tables.steps(records) and 'ltm0_m100' in tables.steps(records)
    assert tables.main([str(tmp_path / 'table2'), '--table', '2']) == 0
    assert 'left out of Tables II and III (method settings the paper does not have; tables.py --steps shows them): ' \
        'ltm0_m100 (ltm_share 0.0, paper 0.5); oclplace_current_m100 (current_share 0.5, paper 0.0)' \
        in capsys.readouterr().err  # each named with what differs


def test_only_keeps_the_named_settings_of_steps(capsys):
    assert tables.main([str(RUNS / 'table2'), '--steps', '--only', 'er_*', 'source_only']) == 0
    out = capsys.readouterr().out
    assert 'er_m100' in out and 'er_m200' in out and 'source_only' in out and 'oclplace' not in out
    with pytest.raises(tables.RecordError, match='no finished run of these settings'):
        tables.main([str(RUNS / 'table2'), '--steps', '--only', 'nothing*'])
    with pytest.raises(tables.RecordError, match='--only works with'):  # the tables have no --only
        tables.main([str(RUNS / 'table2'), '--only', 'er_*'])


def test_a_seed_in_two_records_keeps_the_same_run_in_table_2_and_steps(tmp_path, capsys):
    # Record b.json repeats ER M = 100 seed 0 with other numbers; given after a.json, it loses in both outputs
    # (steps once sorted by run path, and 'b.json:...' would have sorted first).
    import collect
    again = tmp_path / 'again' / 'er_m100' / 's0'
    shutil.copytree(RUNS / 'table2' / 'er_m100' / 's0', again)
    rec = json.loads((again / 'results.json').read_text())
    rec['f1'] = [[0.5] * len(rec['f1'])] * len(rec['f1'])
    (again / 'results.json').write_text(json.dumps(derived(rec)))
    collect.main([str(RUNS / 'table2'), '--out', str(tmp_path / 'zz' / 'a.json')])
    collect.main([str(tmp_path / 'again'), '--out', str(tmp_path / 'b.json')])
    records = tables.load_records([tmp_path / 'zz' / 'a.json', tmp_path / 'b.json'])
    assert tables.table2(records, 'synthetic', with_paper=False).rows[2][1][0].mean == pytest.approx(81.0)
    assert _steps_table(tables.steps(records), 'er_m100')['2 (city)'][-1] == '81.0 ± 1.4'


def slam_record(scores: dict) -> dict:
    """A slam_demo.py results.json of two environments (hand-made numbers)."""
    return {'envs': ['campus', 'garden'], 'scores': scores,
            'latency_ms': {'bev': {'p50': 1.25, 'p95': 4.0}, 'query (BEV + descriptor + search)': {'p50': 9.0, 'p95': 23.5}},
            'lag': {'learned': 152, 'skipped': 194, 'frames_behind_max': 50, 'seconds_behind_max': 23.8,
                    'frames_behind_p95': 50.0, 'learn_ms_per_frame_mean': 309.1, 'catch_up_s': 9.8},
            'odometry_error_m': {'campus/campus/01': {'max_m': 1.39, 'final_m': 0.64}}}


def test_slam_prints_each_detectors_scores_latency_and_lag_from_a_slam_demo_record(tmp_path, capsys):
    row = lambda p, r, f: {'precision': p, 'recall': r, 'f1': f}  # noqa: E731
    path = tmp_path / 'slam.json'
    path.write_text(json.dumps(slam_record({'OCLPlace online': {'campus': row(0.78, 0.71, 0.743),
                                                                 'garden': row(0.5, 0.6, 0.541)},
                                             'Scan Context': {'campus': row(0.86, 0.97, 0.91)},
                                             'MapClosures (per local map)': {}})))
    assert tables.main([str(path), '--slam']) == 0
    out = capsys.readouterr().out
    assert '| OCLPlace online | 0.78 / 0.71 / **0.743** | 0.50 / 0.60 / **0.541** | 0.642 |' in out  # mean F1
    assert '| Scan Context | 0.86 / 0.97 / **0.910** | – | 0.910 |' in out  # no garden score
    assert 'Not installed for this run: MapClosures (per local map).' in out
    assert '| query (BEV + descriptor + search) | 9.0 | 23.5 |' in out
    assert '152 scans learned, 194 skipped' in out and 'campus/01 1.4 at most, 0.6 at the end' in out
    assert 'The whole run' not in out  # a record without time_s
    path.write_text(json.dumps({**json.loads(path.read_text()), 'time_s': 615.0, 'git': 'abc1234'}))
    assert tables.main([str(path), '--slam']) == 0
    assert 'The whole run: 10.2 min at commit abc1234.' in capsys.readouterr().out
    with pytest.raises(tables.RecordError, match=r'--slam prints the SLAM demo report only; drop --latex'):
        tables.main([str(path), '--slam', '--latex'])  # an option it would ignore


def test_slam_names_a_file_that_is_not_a_slam_demo_record(tmp_path):
    run = tmp_path / 'results.json'
    run.write_text(json.dumps({'method': 'er', 'f1': [[0.5]]}))  # an online run's results.json
    with pytest.raises(tables.RecordError, match=r'results.json: not a slam_demo.py results.json \(missing envs, '
                                                 r'scores, latency_ms, lag, odometry_error_m\)'):
        tables.main([str(run), '--slam'])
    run.write_text('{')
    with pytest.raises(tables.RecordError, match=r'results.json: not a slam_demo.py results.json'):
        tables.main([str(run), '--slam'])


def test_world_prints_a_prepare_stats_record_and_names_any_other_file(tmp_path, capsys):
    stats = {'train_frames': 1093, 'stream_pairs': 1092, 'test_frames': 1067, 'revisit_queries': 372, 'segments': 4,
             'same_direction': 240, 'opposite_direction': 132, 'lateral_offset_m': [0.01, 3.46], 'min_support': 3,
             'marginal': 9}
    path = tmp_path / 'world.json'
    path.write_text(json.dumps({'args': ['configs/cpu.yaml'], 'git': 'abc1234', 'environments': {'roads': stats}}))
    assert tables.main([str(path), '--world']) == 0
    assert '| roads | 1093 | 1092 | 1067 | 372 | 4 | 240 / 132 | 0.0-3.5 | 3 | 9 |' in capsys.readouterr().out
    with pytest.raises(tables.RecordError, match=r'--world prints the revisit structure only; drop --seeds'):
        tables.main([str(path), '--world', '--seeds', '0'])
    with pytest.raises(tables.RecordError, match=r'--slam prints the SLAM demo report only; drop --world'):
        tables.main([str(path), '--world', '--slam'])
    del stats['segments']
    path.write_text(json.dumps({'environments': {'roads': stats}}))
    with pytest.raises(tables.RecordError, match=r'world.json: not a prepare.py --stats record \(missing segments\)'):
        tables.main([str(path), '--world'])
    path.write_text(json.dumps({'roads': stats}))  # the statistics alone, without the record around them
    with pytest.raises(tables.RecordError, match=r'world.json: not a prepare.py --stats record \(KeyError'):
        tables.main([str(path), '--world'])


def test_bench_prints_each_target_of_a_bench_report_and_names_any_other_file(tmp_path, capsys):
    # tests/fixtures/bench_quick.json: a real `bench.py --quick` report (2-core CPU, 1 torch thread)
    report = json.loads((FIXTURES / 'bench_quick.json').read_text())
    assert tables.main([str(FIXTURES / 'bench_quick.json'), '--bench']) == 0
    out = capsys.readouterr().out
    assert out.startswith('`bench.py --quick` on AMD EPYC (2 cores, 1 torch thread), torch 2.13.0+cpu, commit')
    rows = {line.split(' | ')[0][2:]: line.split(' | ')[1:] for line in out.splitlines() if line.startswith('| ')}
    assert rows['density BEV, 120 000-point scan, 1 core'] == [
        '2.3 ms (reference pipeline: 11.8 ms; height image 2.81 ms)', '≤ 5 ms ✓, identical output ✓ |']
    cpu = 'OCLPlace step, cpu preset (M = 1000, D = 512, K = 3, batch 8), cpu'
    assert rows[cpu] == ['163 ms train, 4.65 ms embed, 18.7 ms memory work (10.1 %), 5.37 scans/s at one step '
                         'per scan', 'memory ≤ 10 % ✗ |']  # 10.05 % of a step: just over
    assert rows['max-F1 evaluation, N = 4541 × 8192-D'] == ['4.04 s', '≤ 5 s ✓ |']
    assert rows['M: one forgetting pass'] == ['5.01 / 12.6 / 29.1 / 44.5 ms |']
    paper = rows['descriptor, paper preset (201², 8 rot., D = 8192), cpu, fast vs official forward, median of 3']
    assert paper[-1] == '≥ 3× in fp32 ✗ |'
    assert paper[0].startswith('batch 1: 4.7 vs 3.56 img/s (1.32×), channels_last')
    assert rows['descriptor, bf16 + channels_last against fp32, smallest cosine'][1] == '≥ 0.999 ✓ |'
    assert not any('30000' in k for k in rows)  # --quick runs no N = 30 000: no memory row
    only = {**report, 'sections': {'eval': report['sections']['eval']}}  # a report of one section
    path = tmp_path / 'bench.json'
    path.write_text(json.dumps(only))
    assert tables.main([str(path), '--bench']) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith('| ')]
    assert [r.split(' | ')[0] for r in rows if 'what' not in r and 'grows' not in r and '---' not in r] == \
        ['| max-F1 evaluation, N = 4541 × 8192-D', '| N: max-F1 evaluation at N = 1000 / 4541 (8192-D)']
    del only['sections']['eval']['time_target']
    path.write_text(json.dumps(only))
    with pytest.raises(tables.RecordError, match=r"bench.json: not a bench.py report \(KeyError: 'time_target'\)"):
        tables.main([str(path), '--bench'])
    path.write_text('{"machine": ')
    with pytest.raises(tables.RecordError, match=r'bench.json: not a bench.py report'):
        tables.main([str(path), '--bench'])
    path.write_text(json.dumps({**report, 'machine': None}))
    with pytest.raises(tables.RecordError, match=r'bench.json: not a bench.py report \(TypeError'):
        tables.main([str(path), '--bench'])
    with pytest.raises(tables.RecordError, match=f'file not found: {tmp_path / "gone.json"}'):
        tables.main([str(tmp_path / 'gone.json'), '--bench'])
    with pytest.raises(tables.RecordError, match=r'--bench prints the performance summary only; drop --latex'):
        tables.main([str(FIXTURES / 'bench_quick.json'), '--bench', '--latex'])


def test_bench_adds_the_gpu_rows_and_targets_of_a_gpu_report(tmp_path, capsys):
    # The quick CPU report with the keys a CUDA run adds (benchmarks/descriptor.py, online.py, loop_closure.py).
    report = json.loads((FIXTURES / 'bench_quick.json').read_text())
    report['machine']['gpu'] = 'NVIDIA H100'
    desc = report['sections']['descriptor']
    desc['device'] = 'NVIDIA H100'
    for preset in desc['presets'].values():
        for key in [k for k in preset if k.startswith('batch_')]:
            preset[key].update(fast_tf32_img_s_median=3000.0, fast_bf16_img_s_median=2500.0)
    desc['presets']['paper']['batch_32'] = desc['presets']['paper'].pop('batch_4')
    desc['paper_bf16_batch32_ge_2000_img_s'] = True
    online = report['sections']['online']
    online['rows'] = [dict(r, device='cuda') for r in online['rows'] if r['precision'] == 'fp32']
    online['rows'][0]['scans_per_s'] = 12.5  # the paper preset
    lc = report['sections']['loop_closure']
    lc['lag_cuda'], lc['targets'] = dict(lc['lag_cpu'], skipped=3), {'cuda_keeps_up_10hz': False}
    path = tmp_path / 'bench_gpu.json'
    path.write_text(json.dumps(report))
    assert tables.main([str(path), '--bench']) == 0
    out = capsys.readouterr().out
    rows = {line.split(' | ')[0][2:]: line.split(' | ')[1:] for line in out.splitlines() if line.startswith('| ')}
    assert '(2 cores, 1 torch thread, NVIDIA H100)' in out.splitlines()[0]
    paper = rows['descriptor, paper preset (201², 8 rot., D = 8192), NVIDIA H100, fast vs official forward, '
                 'median of 3']
    assert ', tf32 3000, bf16 2500, bf16 + channels_last' in paper[0]
    assert paper[1] == '≥ 3× in fp32 ✗ |'  # TF32 and bf16 do not count: other numbers than the official forward
    assert rows['descriptor, paper preset, bf16, batch 32, GPU'] == ['2500 img/s', '≥ 2000 img/s ✓ |']
    gpu = rows['OCLPlace step, paper preset (M = 1000, D = 8192, K = 3, batch 8), cuda']
    assert gpu[0].endswith('12.5 scans/s at one step per scan')
    assert gpu[1] == 'memory ≤ 10 % ✓; ≥ 10 scans/s ✓ |'
    assert rows['OCLPlace step, cpu preset (M = 1000, D = 512, K = 3, batch 8), cuda'][1] == 'memory ≤ 10 % ✗ |'
    assert rows['background learning against a 10 Hz stream, GPU'] == [
        '50 scans learned, 3 skipped, at most 1 frame behind', 'none skipped ✗ |']


def derived(rec: dict) -> dict:
    """rec with the mF1 and F of its own F1 matrix (load_records refuses a record whose numbers differ)."""
    matrix = np.array(rec['f1'])
    return {**rec, 'mf1': metrics.mean_f1(matrix), 'forgetting': metrics.forgetting(matrix)}


def _write_run(root: Path, setting: str, seed: int, method: str, f1: list, memory_size: int = 500,
               pairs: int | None = None, protocol: str = 'synthetic') -> None:
    run = root / setting / f's{seed}'
    run.mkdir(parents=True)
    envs = ['roads', 'campus', 'city']
    rec = {'method': method, 'seed': seed, 'protocol': protocol, 'memory_size': memory_size, 'envs': envs,
           'f1': f1, 'recall_at_1': f1, 'config': {}}
    rec = derived(rec)
    if pairs is not None:
        rec['mechanisms'] = [{'env': e, 'pairs_formed': pairs + i} for i, e in enumerate(envs[1:])]
    (run / 'results.json').write_text(json.dumps(rec))
    (run / 'done').touch()


def _benchmark_rows(text: str) -> dict[str, list[str]]:
    return {r[0]: r[1:] for r in (line.strip('| ').split(' | ') for line in text.splitlines() if line.startswith('| '))}


def test_benchmark_reports_each_design_target_from_the_runs(tmp_path, capsys):
    fixed = lambda row: [row] * 3  # noqa: E731 (a reference row's model never changes)
    _write_run(tmp_path, 'scan_context', 0, 'scan_context', fixed([0.80, 0.60, 0.40]))
    _write_run(tmp_path, 'source_only', 0, 'source_only', fixed([0.85, 0.30, 0.20]))
    for s in range(2):  # joint counts no stream pairs (it does not stream): the check must not read them
        _write_run(tmp_path, 'joint', s, 'joint', fixed([0.90, 0.70, 0.60 + 0.02 * s]), pairs=0)
    for s in range(5):  # fine-tuning forgets 20 points of roads and 10 of campus: F = 15
        _write_run(tmp_path, 'finetune_m500', s, 'finetune',
                   [[0.85, 0.30, 0.20], [0.75, 0.80, 0.30], [0.65, 0.70, 0.90]], pairs=1200)
        for method, mf1 in (('er', 0.70 + 0.01 * s), ('oclplace', 0.72 + 0.001 * s)):
            _write_run(tmp_path, f'{method}_m500', s, method, fixed([0.9, 0.8, 3 * mf1 - 1.7]))
    assert tables.main([str(tmp_path), '--benchmark']) == 0
    rows = _benchmark_rows(capsys.readouterr().out)
    assert rows['roads'] == ['80.0', '85.0', '90.0', '85.0 → 65.0', '–']
    assert rows['city'] == ['40.0', '20.0', '61.0', '90.0 → 90.0', '1201']
    assert rows['Scan Context within 35-90 on every environment'] == ['40.0-80.0', '✓']
    assert rows['offline model above Scan Context on roads'] == ['85.0 against 80.0', '✓']  # no intervals here
    assert rows['joint mF1 ≥ 70'] == ['73.67 ± 0.47 (2 seeds)', '✓']
    assert rows['fine-tuning F ≥ 10 at M = 500, 5 seeds'] == ['15.00 ± 0.00 (5 seeds)', '✓']
    assert rows["fine-tuning's F1 on roads falls after the later environments"] == \
        ['85.0 after step 0, 65.0 at its lowest, 65.0 at the end', '✓']
    assert rows['every online stream ≥ 1000 pairs'] == ['1200-1201', '✓']
    joint_first = sorted(tables.load_records([tmp_path]), key=lambda r: r['method'] != 'joint')
    assert _benchmark_rows(tables.benchmark(joint_first))['every online stream ≥ 1000 pairs'] == ['1200-1201', '✓']
    assert rows['ER std of mF1 ≤ 2.0 at M = 500, 5 seeds'][1] == '✓'  # std 1.58
    assert rows['OCLPlace std of mF1 ≤ 2.0 at M = 500, 5 seeds'] == ['72.20 ± 0.16 (5 seeds)', '✓']


def test_benchmark_names_what_fails_and_what_too_few_seeds_cannot_show(tmp_path, capsys):
    fixed = lambda row: [row] * 3  # noqa: E731
    _write_run(tmp_path, 'scan_context', 0, 'scan_context', fixed([0.80, 0.95, 0.30]))
    _write_run(tmp_path, 'source_only', 0, 'source_only', fixed([0.75, 0.30, 0.20]))
    for s in range(3):  # fine-tuning gains 5 points on roads, forgets 13 of campus: F = 4, 3 seeds only
        _write_run(tmp_path, 'finetune_m500', s, 'finetune',
                   [[0.75, 0.30, 0.20], [0.80, 0.80, 0.30], [0.85, 0.67, 0.90]], pairs=900)
    for s in range(5):  # ER's seeds spread by 4 points
        _write_run(tmp_path, 'er_m500', s, 'er', fixed([0.9, 0.8, 0.5 + 0.12 * (s % 2)]))
    assert tables.main([str(tmp_path), '--benchmark']) == 0
    rows = _benchmark_rows(capsys.readouterr().out)
    assert rows['Scan Context within 35-90 on every environment'] == \
        ['30.0-95.0; outside: campus 95.0, city 30.0', '✗']
    assert rows['offline model above Scan Context on roads'][1] == '✗'
    for setting, lo in (('scan_context', 0.70), ('source_only', 0.65)):  # bootstrap intervals of each F1
        path = tmp_path / setting / 's0' / 'results.json'
        path.write_text(json.dumps({**json.loads(path.read_text()), 'f1_ci95': [[[lo, lo + 0.2]] * 3] * 3}))
    assert tables.main([str(tmp_path), '--benchmark']) == 0
    rows = _benchmark_rows(capsys.readouterr().out)
    assert rows['roads'][0] == '80.0 (70.0-90.0)'
    assert rows['offline model above Scan Context on roads'] == \
        ['75.0 (65.0-85.0) against 80.0 (70.0-90.0); the 95 % intervals overlap', '✗ by the means only']
    assert rows['joint mF1 ≥ 70'] == ['no joint run', '–']
    assert rows['fine-tuning F ≥ 10 at M = 500, 5 seeds'] == ['4.00 ± 0.00 (3 seeds)', '✗ by 3 of 5 seeds']
    assert rows["fine-tuning's F1 on roads falls after the later environments"][1] == '✗'
    assert rows['every online stream ≥ 1000 pairs'] == ['900-901', '✗']
    assert rows['ER std of mF1 ≤ 2.0 at M = 500, 5 seeds'][1] == '✗'
    assert rows['OCLPlace std of mF1 ≤ 2.0 at M = 500, 5 seeds'] == ['no OCLPlace run', '–']


def test_benchmark_checks_one_protocol_and_prints_nothing_else(tmp_path):
    _write_run(tmp_path, 'source_only', 0, 'source_only', [[0.8, 0.3, 0.2]] * 3)
    with pytest.raises(tables.RecordError, match='--benchmark and --steps each print a report of their own'):
        tables.main([str(tmp_path), '--benchmark', '--steps'])
    with pytest.raises(tables.RecordError, match='--benchmark prints Markdown only: drop --latex'):
        tables.main([str(tmp_path), '--benchmark', '--latex'])
    with pytest.raises(tables.RecordError, match='--cost prints no Table II or III: drop --table, --paper'):
        tables.main([str(tmp_path), '--cost', '--table', '2', '--paper'])
    with pytest.raises(tables.RecordError, match='--steps prints no Table II or III: drop --ablation-memory'):
        tables.main([str(tmp_path), '--steps', '--ablation-memory', '100'])
    with pytest.raises(tables.RecordError, match='--only works with'):
        tables.main([str(tmp_path), '--benchmark', '--only', 'source_only'])
    _write_run(tmp_path / 'real', 'source_only', 0, 'source_only', [[0.8, 0.3, 0.2]] * 3, protocol='real')
    with pytest.raises(tables.RecordError, match='only synthetic runs, not real'):
        tables.main([str(tmp_path), '--benchmark'])


def test_benchmark_names_runs_of_different_environments(tmp_path):
    _write_run(tmp_path, 'source_only', 0, 'source_only', [[0.8, 0.3, 0.2]] * 3)
    _write_run(tmp_path, 'scan_context', 0, 'scan_context', [[0.8, 0.3, 0.2]] * 3)
    path = tmp_path / 'scan_context' / 's0' / 'results.json'
    path.write_text(json.dumps({**json.loads(path.read_text()), 'envs': ['roads', 'city', 'campus']}))
    with pytest.raises(tables.RecordError, match=r"different environments \(.*scan_context/s0: \['roads', 'city'"):
        tables.main([str(tmp_path), '--benchmark'])


def test_cost_sums_each_settings_run_time_over_its_seeds(tmp_path, capsys):
    for setting, method, times in (('er_m500', 'er', (100.0, 140.0, 120.0)), ('joint', 'joint', (400.0,))):
        for seed, t in enumerate(times):
            _write_run(tmp_path, setting, seed, method, [[0.8, 0.3, 0.2]] * 3)
            path = tmp_path / setting / f's{seed}' / 'results.json'
            rec = json.loads(path.read_text())
            path.write_text(json.dumps({**rec, 'time_s': t, 'config': {'num_threads': 1},
                                        'machine': {'cpu': 'AMD EPYC', 'cores': 2}}))
    assert tables.main([str(tmp_path), '--cost']) == 0
    text = capsys.readouterr().out
    rows = _benchmark_rows(text)
    assert rows['er_m500'] == ['3', '1', '100-140', '360'] and rows['joint'] == ['1', '1', '400-400', '400']
    assert '760 s of run time in all (0.21 h) on AMD EPYC × 2; about 0.11 h on 2 one-thread workers ' \
        '(run time / workers)' in text
    assert tables.main([str(tmp_path), '--cost', '--only', 'er*']) == 0
    assert 'joint' not in capsys.readouterr().out
    assert tables.main([str(tmp_path), '--cost', '--seeds', '1', '2']) == 0  # e.g. make quick's seeds only
    rows = _benchmark_rows(capsys.readouterr().out)
    assert rows['er_m500'] == ['2', '1', '120-140', '260'] and 'joint' not in rows
    with pytest.raises(tables.RecordError, match='--seeds 7: no finished run of these seeds'):
        tables.main([str(tmp_path), '--cost', '--seeds', '7'])
    path = tmp_path / 'joint' / 's0' / 'results.json'  # a run on 2 threads: no one-thread-worker estimate
    path.write_text(json.dumps({**json.loads(path.read_text()), 'config': {'num_threads': 2}}))
    assert tables.main([str(tmp_path), '--cost']) == 0
    text = capsys.readouterr().out
    assert text.rstrip().endswith('on AMD EPYC × 2') and "| joint | 1 | 2 |" in text
    _write_run(tmp_path / 'untimed', 'er_m500', 0, 'er', [[0.8, 0.3, 0.2]] * 3)  # no time_s
    with pytest.raises(tables.RecordError, match='records its time_s'):
        tables.main([str(tmp_path / 'untimed'), '--cost'])


def test_runs_prints_every_runs_scores_time_and_commit_sorted(tmp_path, capsys):
    for setting, method, seed, t in (('er_m500', 'er', 1, 120.0), ('er_m500', 'er', 0, 100.0),
                                     ('source_only', 'source_only', 0, 7.0)):
        _write_run(tmp_path, setting, seed, method, [[0.8, 0.3, 0.2], [0.7, 0.6, 0.2], [0.7, 0.5, 0.9]])
        path = tmp_path / setting / f's{seed}' / 'results.json'
        path.write_text(json.dumps({**json.loads(path.read_text()), 'time_s': t, 'git': f'abc{seed}'}))
    assert tables.main([str(tmp_path), '--runs', '--only', 'er*']) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith('| er')]
    assert lines == ['| er_m500 | 0 | er | 500 | 70.00 | 10.00 | 100 | abc0 |',
                     '| er_m500 | 1 | er | 500 | 70.00 | 10.00 | 120 | abc1 |']
    assert tables.main([str(tmp_path), '--runs', '--seeds', '0']) == 0
    rows = _benchmark_rows(capsys.readouterr().out)
    assert rows['source_only'] == ['0', 'source_only', '–', '70.00', '10.00', '7', 'abc0']  # no M: a reference row
    _write_run(tmp_path, 'lwf_m100', 0, 'lwf', [[0.8, 0.3, 0.2]] * 3, memory_size=100)  # no time_s, no git
    assert tables.main([str(tmp_path), '--runs', '--only', 'lwf*']) == 0
    assert _benchmark_rows(capsys.readouterr().out)['lwf_m100'] == ['0', 'lwf', '100', '43.33', '0.00', '–', '–']
    with pytest.raises(tables.RecordError, match='--runs and --steps each print a report of their own'):
        tables.main([str(tmp_path), '--runs', '--steps'])


def test_runs_names_the_record_of_each_row_when_there_are_several(tmp_path, capsys):
    # The same seed of one setting in two sweeps (a rerun at a later commit) would print two rows that differ
    # only in their commit; a 'from' column says which record each comes from.
    for sweep, git in (('first', 'abc1'), ('rerun', 'def2')):
        _write_run(tmp_path / sweep, 'er_m500', 0, 'er', [[0.8, 0.3, 0.2]] * 3)
        path = tmp_path / sweep / 'er_m500' / 's0' / 'results.json'
        path.write_text(json.dumps({**json.loads(path.read_text()), 'git': git}))
    collect.main([str(tmp_path / 'rerun'), '--out', str(tmp_path / 'rerun.json')])
    assert tables.main([str(tmp_path / 'first'), str(tmp_path / 'rerun.json'), '--runs']) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith('| ')]
    assert lines[0].endswith('| commit | from |')
    assert lines[1:] == ['| er_m500 | 0 | er | 500 | 43.33 | 0.00 | – | abc1 | first |',
                         '| er_m500 | 0 | er | 500 | 43.33 | 0.00 | – | def2 | rerun.json |']
    (tmp_path / 'b').mkdir()
    shutil.move(tmp_path / 'rerun', tmp_path / 'b' / 'first')  # two roots of one name: their paths tell them apart
    assert tables.main([str(tmp_path / 'first'), str(tmp_path / 'b' / 'first'), '--runs']) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith('| er')]
    assert [r.split(' | ')[-1] for r in rows] == [f'{tmp_path / "b" / "first"} |', f'{tmp_path / "first"} |']


def test_a_result_quoted_in_the_prose_must_be_printed_by_a_block_of_its_file(tmp_path, capsys):
    shutil.copytree(RUNS / 'table2', tmp_path / 'runs')
    block = tables.render(tables.get_args_parser().parse_args([str(tmp_path / 'runs'), '--table', '2']))
    printed = {n for q in tables.PRINTED.findall(block) for n in (q, *q.split(' ± '))}
    passing = ['12.25', '1.75', '5.3', '8.6', '15.0', '42.42', '1.25', '30.5', '99.99', '2.5', '7.5', '0.25', '1.5']
    assert '81.00' in printed and not printed & {'81.50', '-81.00', '3.5', '81.00 ± 9.99', *passing}
    doc = tmp_path / 'doc.md'
    prose = ('ER reaches 81.00 here (a quote of the block), in 12.25 s on 1.75 GiB, 5.3 / 8.6 ms, 15.0 → 2.5 ms,\n'
             'with `--lr 42.42` and `tau = 7.5`, 1.25× faster, 30.5° off, 0.25–1.5 km; a typo of it, 81.50 %, is\n'
             'not printed, nor -81.00, 81.00 ± 9.99 or 3.5.\n'
             '```text\npython run.py  # 99.99 inside code\n```\n'
             '- a list item\n\n  ```\n  99.99 indented code\n  ```\n')
    doc.write_text(f'{prose}\n<!-- tables.py runs --table 2 -->\n{block}\n<!-- end tables.py -->\n')
    assert tables.typed_in([doc]) == [f'{doc}:2: 81.50', f'{doc}:3: -81.00', f'{doc}:3: 81.00 ± 9.99',
                                      f'{doc}:3: 3.5']  # units, code and sentence ends as meant
    assert tables.main(['--docs', str(doc), '--check']) == 1
    assert f'{doc}:2: 81.50 is quoted in the prose but printed by no tables.py block' in capsys.readouterr().out
    doc.write_text(doc.read_text().replace('; a typo of it, 81.50 %, is\nnot printed, nor -81.00, 81.00 ± 9.99 or 3.5.',
                                           '.\n'))
    assert tables.main(['--docs', str(doc), '--check']) == 0
    # A new record moves the block: regenerating it leaves the old quote stale, and --docs says so.
    path = tmp_path / 'runs' / 'er_m100' / 's0' / 'results.json'
    rec = json.loads(path.read_text())
    rec['f1'][-1] = [v + 0.03 for v in rec['f1'][-1]]
    path.write_text(json.dumps(derived(rec)))
    assert tables.main(['--docs', str(doc)]) == 1
    assert f'{doc}:1: 81.00 is quoted in the prose' in capsys.readouterr().out
    assert tables.refresh_docs([doc], check=True) == []  # the block was rewritten all the same


def test_a_cell_of_runs_with_other_settings_is_refused(tmp_path):
    """Two record sets of one setting name from other presets (say quick's seeds 0-2 and cpu's 3-4) must not
    average into one mean ± std: the error names both runs and the first key that differs. The thread count,
    device and folders may differ between seeds."""
    shutil.copytree(RUNS / 'table2', tmp_path / 'table2')
    cell = tmp_path / 'table2' / 'er_m100'
    first, other = (json.loads((cell / s / 'results.json').read_text()) for s in ('s0', 's1'))
    first['config']['ocl'] = {'stream_batch': 2}
    (cell / 's0' / 'results.json').write_text(json.dumps(first))
    other['config'].update(num_threads=7, run_dir='elsewhere', ocl={'stream_batch': 2})
    other['config']['methods']['oclplace']['memory_forgetting'] = False  # another method's block
    (cell / 's1' / 'results.json').write_text(json.dumps(other))
    assert tables.main([str(tmp_path / 'table2'), '--table', '2']) == 0  # how a run ran is free
    other['config']['ocl']['stream_batch'] = 99
    (cell / 's1' / 'results.json').write_text(json.dumps(other))
    with pytest.raises(tables.RecordError, match=r'Table II, ER at M = 100: runs of other settings in one cell '
                                                 r'\(ocl\.stream_batch: .* in .*er_m100/s0, 99 in .*er_m100/s1\)'):
        tables.table2(tables.load_records([tmp_path / 'table2']), 'synthetic', with_paper=False)


def test_the_settings_check_compares_only_what_reaches_a_cells_numbers():
    """Free: how a run ran (checkpoint interval, evaluation batch, world workers, the SLAM block, the other
    protocol's block, other methods' blocks); a key compared among the records that have it, not only
    against the first; reference rows pool their runs at every M, so memory.size is free for them alone."""
    from utils.records import RecordError, check_one_setting

    def rec(run, method='er', **cfg):
        base = {'protocol': 'synthetic', 'memory': {'size': 500}, 'ocl': {'ckpt_every': 100, 'eval_batch': 64},
                'synthetic': {'world': {'workers': 2}}, 'real': {'data_root': ''}, 'loop_closure': {'top_k': 5},
                'methods': {'er': {'replay_ratio': 0.5}, 'lwf': {'weight': 100.0}}}
        for key, value in cfg.items():  # dotted keys, e.g. ocl__ckpt_every -> ocl.ckpt_every
            *path, leaf = key.split('__')
            block = base
            for p in path:
                block = block.setdefault(p, {})
            block[leaf] = value
        return {'method': method, '_dir': run, 'config': base}

    check_one_setting([rec('a'), rec('b', ocl__ckpt_every=7, ocl__eval_batch=8, synthetic__world__workers=1,
                                     real__data_root='/data', loop_closure__top_k=1, methods__lwf__weight=1.0)],
                      'cell')
    with pytest.raises(RecordError, match=r"cell: .*\(methods\.er\.replay_ratio: 0\.5 in a, 0\.25 in b\)"):
        check_one_setting([rec('a'), rec('b', methods__er__replay_ratio=0.25)], 'cell')
    old = {'method': 'er', '_dir': 'old', 'config': {}}  # a record from before a key existed
    with pytest.raises(RecordError, match=r"\(ocl\.stream_batch: 2 in b, 4 in c\)"):
        check_one_setting([old, rec('b', ocl__stream_batch=2), rec('c', ocl__stream_batch=4)], 'cell')
    with pytest.raises(RecordError, match=r"memory\.size"):
        check_one_setting([rec('a'), rec('b', memory__size=100)], 'cell')
    check_one_setting([rec('a'), rec('b', memory__size=100)], 'cell', free=tables.REFERENCE_FREE)


def test_a_caption_of_mostly_one_seed_cells_says_so():
    S = tables.Stat
    rows = [(['A'], [S(70.0, 0.0, 1)]), (['B'], [S(69.0, 0.0, 1)]), (['C'], [S(60.0, 1.0, 5)])]
    table = tables.Table('t', ['Method'], [tables.Column('mF1 (%) ↑', '', 'max')], rows)
    note = tables.seeds_note(table)
    assert note.startswith('one seed per cell (no std) unless shown as (n = k)') and '1 seeds' not in note
    assert tables.markdown(table).splitlines()[4:] == ['| A | **70.00** |', '| B | 69.00 |',
                                                       '| C | 60.00 ± 1.00 (n = 5) |']
