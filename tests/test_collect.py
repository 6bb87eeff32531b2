"""collect.py: a sweep's finished runs as one committed record file that tables.py reads like the runs."""
import json
import shutil
from pathlib import Path

import pytest

import collect
import tables
from utils.records import RecordError, load_records

RUNS = Path(__file__).parent / 'fixtures' / 'runs'


def test_record_file_gives_the_same_tables_as_the_runs(tmp_path, capsys):
    out = tmp_path / 'results' / 'table2.json'
    collect.main([str(RUNS / 'table2'), '--out', str(out)])
    data = json.loads(out.read_text())
    assert data['sweep'] == 'table2' and len(data['records']) == len(load_records([RUNS / 'table2'])) == 14
    assert all('evaluations' not in r for r in data['records'])
    assert {r['run'] for r in data['records']} >= {'er_m100/s0', 'er_m100/s1'}
    capsys.readouterr()
    assert tables.main([str(RUNS / 'table2'), '--table', '2']) == 0
    from_runs = capsys.readouterr().out
    assert tables.main([str(out), '--table', '2']) == 0
    assert capsys.readouterr().out == from_runs


def test_bad_record_files_and_empty_sweeps_are_one_line_errors(tmp_path):
    bad = tmp_path / 'bad.json'
    bad.write_text('{"records": [{"method": "er"}]}')
    with pytest.raises(RecordError, match='bad.json: records miss keys'):
        load_records([bad])
    bad.write_text('[1, 2]')
    with pytest.raises(RecordError, match='not a record file'):
        load_records([bad])
    with pytest.raises(RecordError, match='no finished run'):
        collect.main([str(tmp_path), '--out', str(tmp_path / 'x.json')])


def test_only_keeps_the_matching_settings_and_names_patterns_that_match_nothing(tmp_path):
    out = tmp_path / 'm100.json'
    collect.main([str(RUNS / 'table2'), '--only', '*_m100', '--out', str(out)])
    runs = {r['run'] for r in json.loads(out.read_text())['records']}
    assert runs and all(r.split('/')[0].endswith('_m100') for r in runs)
    everything = {str(Path(r['_dir']).relative_to(RUNS / 'table2')) for r in load_records([RUNS / 'table2'])}
    assert runs == {r for r in everything if r.split('/')[0].endswith('_m100')} != everything
    with pytest.raises(RecordError, match=r'--only nothing\*: no finished run'):
        collect.main([str(RUNS / 'table2'), '--only', 'nothing*', '--out', str(tmp_path / 'x.json')])
    assert not (tmp_path / 'x.json').exists()


def test_add_keeps_the_records_of_the_file_and_refuses_a_run_it_holds(tmp_path):
    out = tmp_path / 'budgets.json'
    with pytest.raises(RecordError, match='--add adds to an existing record file'):
        collect.main([str(RUNS / 'table2'), '--only', '*_m100', '--out', str(out), '--add'])
    collect.main([str(RUNS / 'table2'), '--only', '*_m100', '--out', str(out)])
    first = json.loads(out.read_text())['records']
    collect.main([str(RUNS / 'table2'), '--only', '*_m200', '--out', str(out), '--add'])
    both = json.loads(out.read_text())['records']
    m200 = [r for r in both if r['run'].split('/')[0].endswith('_m200')]
    assert m200 and [r for r in both if r not in m200] == first  # the file's records are kept as they were
    runs = {str(Path(r['_dir']).relative_to(RUNS / 'table2')) for r in load_records([RUNS / 'table2'])}
    assert {r['run'] for r in both} == {r for r in runs if not r.startswith('source_only')}
    before = out.read_bytes()
    with pytest.raises(RecordError, match=r'already holds .*_m200/s0'):
        collect.main([str(RUNS / 'table2'), '--only', '*_m200', '--out', str(out), '--add'])
    assert out.read_bytes() == before  # nothing written
    shutil.copytree(RUNS / 'table2' / 'er_m100', tmp_path / 'later' / 'er_m100_x')  # another sweep folder
    collect.main([str(tmp_path / 'later'), '--out', str(out), '--add'])
    assert json.loads(out.read_text())['sweep'] == 'table2, later'  # where the file's runs came from


def test_seeds_keep_only_those_seeds_so_a_later_seed_adds_to_a_file_that_holds_the_others(tmp_path):
    out = tmp_path / 'budgets.json'
    collect.main([str(RUNS / 'table2'), '--only', '*_m100', '--seeds', '0', '--out', str(out)])
    assert {r['seed'] for r in json.loads(out.read_text())['records']} == {0}
    collect.main([str(RUNS / 'table2'), '--only', '*_m100', '--seeds', '1', '--out', str(out), '--add'])
    runs = {r['run'] for r in json.loads(out.read_text())['records']}
    assert {'er_m100/s0', 'er_m100/s1'} <= runs and {r.split('/')[1] for r in runs} == {'s0', 's1'}
    with pytest.raises(RecordError, match='--seeds 7: no finished run'):
        collect.main([str(RUNS / 'table2'), '--seeds', '7', '--out', str(tmp_path / 'x.json')])


def test_bad_sweep_folder_and_out_path_are_named(tmp_path):
    with pytest.raises(RecordError, match=r'nothere: folder not found'):
        collect.main([str(tmp_path / 'nothere'), '--out', str(tmp_path / 'r.json')])
    (tmp_path / 'file').write_text('x')
    with pytest.raises(ValueError, match=r'--out .*file is a file, not a folder'):
        collect.main([str(tmp_path), '--out', str(tmp_path / 'file' / 'r.json')])
    with pytest.raises(RecordError, match=r'er_m100: a setting folder \(its run s0 lies right below it\); give the '
                                          r'sweep folder above it, .*table2, with --only er_m100'):
        collect.main([str(RUNS / 'table2' / 'er_m100'), '--out', str(tmp_path / 'r.json')])
    with pytest.raises(RecordError, match=r's0: a run folder; give the sweep folder'):
        collect.main([str(RUNS / 'table2' / 'er_m100' / 's0'), '--out', str(tmp_path / 'r.json')])
    assert not (tmp_path / 'r.json').exists()


def test_stand_alone_run_folders_collect_under_their_own_names(tmp_path):
    # make demo's runs/demo/<method>: each folder is its own setting, so the record keeps their names
    collect.main([str(RUNS.parent / 'demo_runs'), '--out', str(tmp_path / 'r.json')])
    assert sorted(tables.setting(r) for r in load_records([tmp_path / 'r.json'])) == \
        ['er', 'finetune', 'oclplace', 'source_only']
