"""sweep.py with a fake runner (no training), and the committed Table II / III cell configs."""
import json
import os
import signal
import subprocess
import sys
import threading
import time
import types
from pathlib import Path

import pytest

import sweep
from tests.test_pipeline import alive
from utils.config import ConfigError, load_config

REPO = Path(__file__).resolve().parents[1]
CELLS = ['configs/table3/a_none.yaml', 'configs/table3/d_all.yaml']


@pytest.fixture
def fake_launch(monkeypatch):
    """Replace the run_ocl.py subprocess: record the call and finish the run (results.json + done)."""
    calls = []

    def launch(job, threads):
        calls.append((job, threads))
        job.run_dir.mkdir(parents=True, exist_ok=True)
        (job.run_dir / 'results.json').write_text('{}')
        (job.run_dir / 'done').write_text('ok\n')
        return 0

    monkeypatch.setattr(sweep, 'launch', launch)
    return calls


def test_second_launch_of_a_finished_sweep_runs_nothing(tmp_path, fake_launch):
    args = [*CELLS, '--seeds', '2', '--workers', '2', '--root', str(tmp_path)]
    assert sweep.main(args) == 0
    assert sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.glob('*/*/*/done')) == [
        'table3/a_none/s0/done', 'table3/a_none/s1/done', 'table3/d_all/s0/done', 'table3/d_all/s1/done']
    assert len(fake_launch) == 4
    assert sweep.main(args) == 0
    assert len(fake_launch) == 4


def test_first_seed_runs_only_the_later_seeds(tmp_path, fake_launch):
    """Seeds 3 and 4 of a sweep whose seeds 0-2 ran elsewhere: only s3 and s4, with their own seed."""
    assert sweep.main([CELLS[0], '--seeds', '2', '--first-seed', '3', '--root', str(tmp_path)]) == 0
    assert sorted((job.run_dir.name, job.seed) for job, _ in fake_launch) == [('s3', 3), ('s4', 4)]
    assert all(f'seed={job.seed}' in job.command(1) for job, _ in fake_launch)
    with pytest.raises(sweep.SweepError, match='--first-seed'):
        sweep.main([CELLS[0], '--first-seed', '-1', '--root', str(tmp_path)])


def test_incomplete_runs_rerun_or_are_cleaned(tmp_path, fake_launch, monkeypatch, capsys):
    args = [*CELLS, '--seeds', '2', '--root', str(tmp_path)]
    sweep.main(args)
    crashed = tmp_path / 'table3' / 'd_all' / 's1'
    (crashed / 'done').unlink()
    sweep.main(args + ['--dry-run'])
    assert len(fake_launch) == 4
    sweep.main(args + ['--clean', '--dry-run'])
    assert crashed.is_dir()
    sweep.main(args + ['--clean'])
    assert not crashed.exists() and (tmp_path / 'table3' / 'd_all' / 's0' / 'done').is_file()
    from utils.locks import _held
    assert crashed.resolve() not in _held  # held while removed, then let go
    # a run that takes its folder after --clean asked who holds it keeps the folder
    (crashed / 'checkpoints').mkdir(parents=True)
    proc = subprocess.Popen([sys.executable, '-c', 'import sys; from utils.locks import hold_folder; '
                             'hold_folder(sys.argv[1], "late.py"); print("held", flush=True); sys.stdin.read()',
                             str(crashed)], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline() == 'held\n'
        monkeypatch.setattr(sweep, 'folder_holder', lambda folder: None)  # as if asked just before it started
        sweep.main(args + ['--clean'])
        assert (crashed / 'checkpoints').is_dir() and 'late.py' in capsys.readouterr().out
    finally:
        proc.kill()
        proc.wait()
    sweep.main(args)
    assert [job.run_dir for job, _ in fake_launch[4:]] == [crashed]


def test_dry_run_shows_the_thread_count_the_runs_get(tmp_path, fake_launch, capsys, monkeypatch):
    """Wave 1 holds one run, yet it gets cores // workers threads like every other (the count changes the
    numbers); the dry run once printed cores // 1 for it."""
    monkeypatch.setattr(sweep, 'usable_cores', lambda: 4)
    args = [*CELLS, '--seeds', '2', '--workers', '2', '--root', str(tmp_path)]
    assert sweep.main(args + ['--dry-run']) == 0
    shown = [line.split('num_threads=')[1] for line in capsys.readouterr().out.splitlines() if 'run_ocl.py' in line]
    assert len(shown) == 4 and set(shown) == {'2'}
    assert sweep.main(args) == 0
    assert {threads for _, threads in fake_launch} == {2}


def test_waves_keep_shared_caches_single_writer(tmp_path):
    jobs = sweep.plan([Path(c) for c in CELLS], 3, tmp_path, [], [])
    names = [[f'{j.run_dir.parent.name}/s{j.seed}' for j in w] for w in sweep.waves(jobs)]
    assert names == [['a_none/s0'], ['d_all/s0'], ['a_none/s1', 'a_none/s2', 'd_all/s1', 'd_all/s2']]


def test_a_source_only_run_leads_the_first_wave(tmp_path):
    cells = [REPO / 'configs' / 'table2' / f'{c}.yaml' for c in ('er_m500', 'source_only', 'scan_context')]
    jobs = sweep.plan(cells, 2, tmp_path, [], [])
    names = [[f'{j.run_dir.parent.name}/s{j.seed}' for j in w] for w in sweep.waves(jobs)]
    assert names == [['source_only/s0'], ['er_m500/s0', 'scan_context/s0'],
                     ['er_m500/s1', 'source_only/s1', 'scan_context/s1']]


def test_a_training_free_row_neither_leads_nor_counts_as_the_built_offline_model(tmp_path):
    """Scan Context builds no offline model: first in the list, it must not be the lead, and its finished run
    must not let the first seeds of two trained cells start together, both building the model."""
    cells = [REPO / 'configs' / 'table2' / f'{c}.yaml' for c in ('scan_context', 'er_m500', 'agem_m500')]
    jobs = sweep.plan(cells, 1, tmp_path, [], [])
    assert [[j.run_dir.parent.name for j in w] for w in sweep.waves(jobs)][0] == ['er_m500']
    done = tmp_path / 'scan_context' / 's0'
    done.mkdir(parents=True)
    (done / 'results.json').write_text(json.dumps({'method': 'scan_context'}))
    (done / 'done').write_text('ok\n')
    todo = [j for j in sweep.plan(cells, 1, tmp_path, [], []) if not j.done]
    assert [[j.run_dir.parent.name for j in w] for w in sweep.waves(todo)] == [['er_m500'], ['agem_m500']]


def test_long_runs_start_first_within_a_wave(tmp_path):
    cells = [REPO / 'configs' / 'table2' / f'{c}.yaml' for c in ('er_m500', 'scan_context', 'agem_m500', 'joint')]
    jobs = sweep.plan(cells, 2, tmp_path, [], [])
    names = [[f'{j.run_dir.parent.name}/s{j.seed}' for j in w] for w in sweep.waves(jobs)]
    assert names == [['er_m500/s0'], ['joint/s0', 'agem_m500/s0', 'scan_context/s0'],
                     ['joint/s1', 'agem_m500/s1', 'er_m500/s1', 'scan_context/s1']]


def test_finished_runs_have_built_their_caches_so_a_relaunch_needs_no_lone_wave(tmp_path):
    cells = [REPO / 'configs' / 'table2' / f'{c}.yaml' for c in ('er_m500', 'oclplace_m500', 'source_only')]
    for cell, seed in (('er_m500', 0), ('oclplace_m500', 0), ('oclplace_m500', 1)):  # a 3-seed sweep, part done
        (tmp_path / cell / f's{seed}').mkdir(parents=True)
        (tmp_path / cell / f's{seed}' / 'done').write_text('ok\n')
    (tmp_path / 'source_only' / 's0').mkdir(parents=True)  # started, never finished: builds nothing
    todo = [j for j in sweep.plan(cells, 4, tmp_path, [], []) if not j.done]
    names = [[f'{j.run_dir.parent.name}/s{j.seed}' for j in w] for w in sweep.waves(todo)]
    # source_only has no finished run, so its first seed still goes before its others; nothing runs alone
    assert names == [['source_only/s0'], ['oclplace_m500/s2', 'oclplace_m500/s3', 'er_m500/s1', 'er_m500/s2',
                                          'er_m500/s3', 'source_only/s1', 'source_only/s2', 'source_only/s3']]
    # with the source-only row finished too, more seeds of every cell start at once
    (tmp_path / 'source_only' / 's0' / 'done').write_text('ok\n')
    todo = [j for j in sweep.plan(cells, 4, tmp_path, [], []) if not j.done]
    assert [len(w) for w in sweep.waves(todo)] == [len(todo)]


def test_command_applies_preset_then_cell_then_overrides(tmp_path):
    preset = REPO / 'configs' / 'cpu.yaml'
    job = sweep.plan([REPO / CELLS[0]], 1, tmp_path, [str(preset)], ['ocl.lr=2e-4'])[0]
    cmd = job.command(threads=3)
    assert cmd[1:4] == [str(REPO / 'run_ocl.py'), '--resume', str(preset)]
    assert cmd[4:] == [str(REPO / CELLS[0]), 'seed=0', f'run_dir={tmp_path / "a_none" / "s0"}',
                       'progress=false', 'num_threads=3', 'ocl.lr=2e-4']


def test_bad_arguments_fail_before_anything_runs(tmp_path, fake_launch):
    with pytest.raises(sweep.SweepError, match='sets seed and run_dir'):
        sweep.main([CELLS[0], '--set', 'seed=3', '--root', str(tmp_path)])
    with pytest.raises(ConfigError, match="unknown key 'ocl.lrr'"):
        sweep.main([CELLS[0], '--set', 'ocl.lrr=1', '--root', str(tmp_path)])
    with pytest.raises(sweep.SweepError, match='matches no file'):
        sweep.main(['configs/table9/*.yaml', '--root', str(tmp_path)])
    with pytest.raises(ConfigError, match='ltm_share .* current_share .* must be <= 1'):  # the method's own check
        sweep.main(['configs/table2/oclplace_m500.yaml', '--set', 'methods.oclplace.current_share=0.8',
                    '--root', str(tmp_path), '--dry-run'])
    assert fake_launch == []


def test_finished_run_of_another_sweep_is_reported(tmp_path, fake_launch, capsys):
    job = sweep.plan([REPO / CELLS[0]], 1, tmp_path / 'table3', [], ['ocl.lr=2e-4'])[0]
    job.run_dir.mkdir(parents=True)
    (job.run_dir / 'sweep.json').write_text('{"configs": ["other.yaml"], "sets": []}')
    (job.run_dir / 'done').write_text('ok\n')
    sweep.main([CELLS[0], '--seeds', '1', '--set', 'ocl.lr=2e-4', '--root', str(tmp_path)])
    assert 'finished with other configs' in capsys.readouterr().err and fake_launch == []


TABLE3 = {'a_none': (False, False, False), 'b_loop': (True, False, False), 'c_loop_forget': (True, True, False),
          'd_all': (True, True, True), 'e_loop_consol': (True, False, True), 'f_forget_consol': (False, True, True)}


def test_cell_configs_hold_their_cell():
    table2 = sorted((REPO / 'configs' / 'table2').glob('*_m*.yaml'))
    assert len(table2) == 28
    for path in table2:
        method, size = path.stem.rsplit('_m', 1)
        cfg = load_config([path])
        assert (cfg['method']['name'], cfg['memory']['size']) == (method, int(size)), path.name
    for stem, flags in TABLE3.items():
        cfg = load_config([REPO / 'configs' / 'table3' / f'{stem}.yaml'])
        block = cfg['methods']['oclplace']
        got = (block['loop_aware_mining'], block['memory_forgetting'], block['hardness_consolidation'])
        assert (cfg['method']['name'], cfg['memory']['size'], got) == ('oclplace', 500, flags), stem
    # One override switches the protocol of any cell.
    assert load_config([table2[0]], ['protocol=real'])['protocol'] == 'real'


def test_local_pool_runs_subprocesses_and_reports_failures(tmp_path, monkeypatch, capsys):
    # A stand-in for run_ocl.py: writes `done` for seed 0, fails with a message on stderr for seed 1.
    script = ('import sys, pathlib; d = pathlib.Path(sys.argv[1])\n'
              'if d.name == "s1": sys.exit("boom")\n'
              '(d / "done").write_text("ok")')
    monkeypatch.setattr(sweep.Job, 'command', lambda self, threads: [sys.executable, '-c', script, str(self.run_dir)])
    jobs = sweep.plan([REPO / CELLS[0]], 2, tmp_path, [], [])
    failed = sweep.run_local(jobs, workers=2)
    assert failed == [jobs[1]] and jobs[0].done
    lines = capsys.readouterr().out.splitlines()  # the lead (seed 0) first, alone, then seed 1
    assert lines[0].strip().startswith(f'ok  {jobs[0].run_dir}  (') and lines[0].endswith('; 1 of 2 ended)')
    assert lines[1].strip().startswith(f'FAILED (exit 1)  {jobs[1].run_dir}') and lines[1].endswith('; 2 of 2 ended)')
    assert (jobs[1].run_dir / 'stderr.txt').read_text().strip() == 'boom'
    assert json.loads((jobs[0].run_dir / 'sweep.json').read_text()) == {
        'configs': ['configs/table3/a_none.yaml'], 'sets': []}


def test_time_left_scales_the_ended_runs_by_cost_and_shares_it_between_workers():
    # 600 s per unit of cost; left: a run of cost 2 that ran 200 s (1000 s to go) and three of cost 1 (600 s)
    assert sweep.time_left([(1.0, 500.0), (1.0, 700.0)], [(2.0, 200.0)], [1.0] * 3, workers=2) == 1400.0
    assert sweep.time_left([(1.0, 600.0)], [(1.0, 900.0)], [], workers=1) == 0.0  # running over: not negative
    assert sweep.time_left([(1.0, 600.0)], [], [3.0, 0.5], workers=4) == 1800.0  # the longest run left bounds it
    assert sweep.time_left([], [(1.0, 10.0)], [1.0], workers=1) is None  # no rate yet
    assert [sweep.duration(s) for s in (42.4, 59.6, 1000, 11_100)] == ['42 s', '1 min', '17 min', '3 h 05 min']


def test_each_ended_run_is_printed_with_the_time_left_from_the_runs_after_the_lead(tmp_path, monkeypatch, capsys):
    """One worker, a fake clock: the lead's 10 000 s (the world and the offline model) and a run that fails
    after 5 s teach no rate; the one succeeded 600 s run at cost 1.2 does."""
    clock = [0.0]
    took = {'s0': (10_000.0, 0), 's1': (600.0, 0), 's2': (5.0, 1), 's3': (600.0, 0)}  # seconds, exit code

    def launch(job, threads):
        seconds, code = took[job.run_dir.name]
        clock[0] += seconds
        return code
    monkeypatch.setattr(sweep, 'launch', launch)
    monkeypatch.setattr(sweep, 'time', types.SimpleNamespace(time=lambda: clock[0]))
    jobs = sweep.plan([REPO / CELLS[0]], 4, tmp_path, [], [])
    assert [j.cost for j in jobs] == [1.2] * 4 and sweep.stages(jobs)[0] is jobs[0]
    assert sweep.run_local(jobs, workers=1) == [jobs[2]]
    tails = [line.split('  (')[1] for line in capsys.readouterr().out.splitlines()]
    assert tails == ['2 h 47 min; 1 of 4 ended)', '10 min; 2 of 4 ended, about 20 min left)',
                     '5 s; 3 of 4 ended, about 10 min left)', '10 min; 4 of 4 ended)']



def test_a_run_resumed_from_a_checkpoint_teaches_no_rate(tmp_path, monkeypatch, capsys):
    """After a relaunch, a killed run that resumes runs only its rest (60 s here): counted as a whole run, it
    would put the time left at a tenth of the truth."""
    clock = [0.0]
    took = {'s0': (10_000.0, 0), 's1': (60.0, 0), 's2': (600.0, 0), 's3': (600.0, 0)}

    def launch(job, threads):
        clock[0] += took[job.run_dir.name][0]
        return 0
    monkeypatch.setattr(sweep, 'launch', launch)
    monkeypatch.setattr(sweep, 'time', types.SimpleNamespace(time=lambda: clock[0]))
    jobs = sweep.plan([REPO / CELLS[0]], 4, tmp_path, [], [])
    (jobs[1].run_dir / 'checkpoints').mkdir(parents=True)
    (jobs[1].run_dir / 'checkpoints' / 'last.pth').write_bytes(b'x')  # s1 was killed mid-run
    assert sweep.run_local(jobs, workers=1) == []
    tails = [line.split('  (')[1] for line in capsys.readouterr().out.splitlines()]
    assert tails == ['2 h 47 min; 1 of 4 ended)', '1 min; 2 of 4 ended)',
                     '10 min; 3 of 4 ended, about 10 min left)', '10 min; 4 of 4 ended)']


def test_quick_mode_is_table2_at_m500_with_the_reference_rows_3_seeds_quick_preset(tmp_path, fake_launch, capsys):
    assert sweep.main(['--quick', '--dry-run', '--root', str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f'sweep {tmp_path / "quick"}: 30 runs' in out and fake_launch == []
    cells = {line.split()[3].rsplit('/', 1)[1] for line in out.splitlines() if 'run_ocl.py' in line}
    assert cells == {f'{m}_m500.yaml' for m in ('finetune', 'lwf', 'ewcpp', 'agem', 'er', 'incloud', 'oclplace')} | {
        'source_only.yaml', 'scan_context.yaml', 'joint.yaml'}
    assert all(line.split()[2].endswith('configs/quick.yaml') for line in out.splitlines() if 'run_ocl.py' in line)


def test_slurm_path_through_submitits_local_executor(tmp_path, capsys):
    """--slurm for real: submitit's local executor runs the job arrays of the debug protocol as subprocesses."""
    pytest.importorskip('submitit')
    bad = tmp_path / 'bad.yaml'  # passes the config check, fails when run_ocl.py loads its checkpoint
    bad.write_text(f'_base_: {REPO / "configs" / "debug.yaml"}\npretrain: {{checkpoint: {tmp_path / "none.pth"}}}\n')
    args = ['configs/debug.yaml', str(bad), '--seeds', '1', '--root', str(tmp_path / 'runs'), '--name', 'sl',
            '--slurm', '--slurm-cluster', 'local', '--slurm-gpus', '0', '--slurm-cpus', '1',
            '--set', f'cache_dir={tmp_path / "cache"}']
    sweep_dir = tmp_path / 'runs' / 'sl'
    assert sweep.main(args) == 1
    out = capsys.readouterr().out
    assert (sweep_dir / 'debug' / 's0' / 'done').is_file() and not (sweep_dir / 'bad' / 's0' / 'done').exists()
    assert f'ok  {sweep_dir / "debug" / "s0"}' in out and f'FAILED (exit 1)  {sweep_dir / "bad" / "s0"}' in out
    logs = out.split('logs: ')[1].split()[0].rstrip(',')
    assert Path(logs).parent == sweep_dir / '_slurm' and Path(logs).is_file()  # submitit's log of the job
    assert 'none.pth' in (sweep_dir / 'bad' / 's0' / 'stderr.txt').read_text()
    assert not (sweep_dir / '_slurm' / sweep.QUEUED).exists()  # a local executor waits: nothing stays queued
    assert sweep.main(args) == 1  # resubmission: the finished run is skipped, the failed one runs again
    out = capsys.readouterr().out
    assert '2 runs, 1 finished (skipped), 1 to run' in out and out.count('submitted 1 runs') == 1
    assert 'debug/s0' not in out.split('to run')[1]


def test_every_wave_runs_with_the_same_thread_count(tmp_path, fake_launch, monkeypatch):
    # The count changes a run's numbers: the first wave's lone run must not get every core.
    monkeypatch.setattr(sweep, 'usable_cores', lambda: 4)
    assert sweep.main([*CELLS, '--seeds', '2', '--workers', '2', '--root', str(tmp_path)]) == 0
    assert len(fake_launch) == 4 and {threads for _, threads in fake_launch} == {2}


def test_a_later_seed_starts_when_its_cells_first_seed_ends_not_when_the_wave_does(tmp_path, monkeypatch):
    # Lead source_only/s0 alone; then joint/s0 (long) and er_m500/s0 (short). er_m500/s1 needs only er_m500/s0:
    # it must start while joint/s0 still runs (waves would hold it until joint/s0 ends; joint/s0 here waits
    # for it, up to 10 s, and records whether it came).
    cells = [REPO / 'configs' / 'table2' / f'{c}.yaml' for c in ('er_m500', 'source_only', 'joint')]
    jobs = sweep.plan(cells, 2, tmp_path, [], [])
    er_s1_started, events = threading.Event(), []

    def launch(job, threads):
        name = f'{job.run_dir.parent.name}/s{job.seed}'
        events.append(name)
        if name == 'er_m500/s1':
            er_s1_started.set()
        if name == 'joint/s0':
            events.append(f'joint/s0 saw er_m500/s1: {er_s1_started.wait(timeout=10)}')
        return 1 if name == 'source_only/s1' else 0

    monkeypatch.setattr(sweep, 'launch', launch)
    failed = sweep.run_local(jobs, 2)
    assert events[0] == 'source_only/s0' and 'joint/s0 saw er_m500/s1: True' in events
    assert events.index('joint/s1') > events.index('joint/s0 saw er_m500/s1: True')  # after its own first seed
    assert len([e for e in events if '/s' in e and 'saw' not in e]) == 6  # every run once
    assert [f'{j.run_dir.parent.name}/s{j.seed}' for j in failed] == ['source_only/s1']


def test_prerequisites_are_the_lead_and_the_cells_first_seed(tmp_path):
    cells = [REPO / 'configs' / 'table2' / f'{c}.yaml' for c in ('er_m500', 'source_only')]
    order = sweep.prerequisites(sweep.plan(cells, 2, tmp_path, [], []))
    names = [f'{j.run_dir.parent.name}/s{j.seed}' for j, _ in order]
    assert names == ['source_only/s0', 'er_m500/s0', 'er_m500/s1', 'source_only/s1']
    assert [after for _, after in order] == [[], [0], [0, 1], [0]]


def _sleeping_jobs(tmp_path, monkeypatch, n):
    """n jobs whose 'run' sleeps a minute and writes its pid first (a stand-in for run_ocl.py)."""
    jobs = sweep.plan([REPO / CELLS[0]], n, tmp_path, [], [])
    monkeypatch.setattr(sweep.Job, 'command', lambda job, threads: [
        sys.executable, '-c', f'import os, time; open({str(job.run_dir / "pid")!r}, "w").write(str(os.getpid())); '
        'time.sleep(60)'])
    return jobs


def _pids(jobs, deadline=30.0):
    end = time.time() + deadline
    while time.time() < end:
        if all((j.run_dir / 'pid').is_file() and (j.run_dir / 'pid').read_text() for j in jobs):
            return [int((j.run_dir / 'pid').read_text()) for j in jobs]
        time.sleep(0.05)
    raise AssertionError('the runs did not start')


def test_an_interrupted_sweep_stops_its_runs_and_starts_no_more(tmp_path, monkeypatch):
    """Ctrl-C or SIGTERM of the sweep: the running runs get SIGTERM at once (the sweep used to wait for them
    to end) and the waiting ones never start."""
    monkeypatch.setattr(sweep, 'STOPPING', threading.Event())
    jobs = _sleeping_jobs(tmp_path, monkeypatch, 3)  # 2 workers: two run, the third waits for a free one
    monkeypatch.setattr(sweep, 'prerequisites', lambda js: [(j, []) for j in js])
    monkeypatch.setattr(sweep, 'stages', lambda js: (None, js, []))
    pids = []

    def interrupt():  # Ctrl-C once both runs are up: KeyboardInterrupt in the main thread, inside run_local
        pids.extend(_pids(jobs[:2]))
        os.kill(os.getpid(), signal.SIGINT)
    # Python's own Ctrl-C handler: a shell without job control starts background jobs (a CI runner's, a
    # nohup'd make test) with SIGINT ignored, and pytest inherits that
    old = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        threading.Thread(target=interrupt).start()
        t0 = time.time()
        with pytest.raises(KeyboardInterrupt):
            sweep.run_local(jobs, workers=2)
    finally:
        signal.signal(signal.SIGINT, old)
    assert time.time() - t0 < 20 and len(pids) == 2  # not the runs' 60 s
    assert not any(alive(pid) for pid in pids)
    assert not (jobs[2].run_dir / 'pid').exists()  # never started
    assert sweep.launch(jobs[2], 1) == 130


@pytest.mark.skipif(not sys.platform.startswith('linux'), reason='PR_SET_PDEATHSIG is Linux only')
def test_a_sigkilled_sweep_takes_its_runs_with_it(tmp_path):
    """A sweep killed outright (SIGKILL, the OOM killer) runs no handler: its runs get SIGTERM from the
    kernel (die_with_parent), instead of running on as orphans that hold their folders."""
    script = tmp_path / 'sweeper.py'
    script.write_text(f'''import sys, types
sys.path.insert(0, {str(REPO)!r})
import sweep
job = sweep.plan([sweep.Path({str(REPO / CELLS[0])!r})], 1, sweep.Path({str(tmp_path)!r}), [], [])[0]
sweep.Job.command = lambda self, threads: [sys.executable, '-c', "import os, time; open({str(tmp_path / 'a_none' / 's0' / 'pid')!r}, 'w').write(str(os.getpid())); time.sleep(60)"]
sweep.launch(job, 1)
''')
    parent = subprocess.Popen([sys.executable, str(script)])
    pid_file = tmp_path / 'a_none' / 's0' / 'pid'
    end = time.time() + 30
    while not (pid_file.is_file() and pid_file.read_text()):
        assert time.time() < end and parent.poll() is None, 'the run did not start'
        time.sleep(0.05)
    child = int(pid_file.read_text())
    parent.kill()
    parent.wait()
    end = time.time() + 15
    while alive(child):
        assert time.time() < end, 'the run outlived its killed sweep'
        time.sleep(0.05)


def test_a_finished_run_is_stale_only_when_its_sweep_json_names_other_configs(tmp_path):
    job = sweep.plan([REPO / CELLS[0]], 1, tmp_path, [], [])[0]
    job.run_dir.mkdir(parents=True)
    assert not job.stale()  # no sweep.json (a run made by hand)
    (job.run_dir / 'sweep.json').write_text(json.dumps(job.identity()))
    assert not job.stale()  # what launch writes for this job: the same sweep, no warning on a relaunch
    (job.run_dir / 'sweep.json').write_text(json.dumps({**job.identity(), 'sets': ['seed=9']}))
    assert job.stale()
    (job.run_dir / 'sweep.json').write_text('{"configs": [')  # truncated (a full disk): cannot tell
    assert not job.stale()


def test_a_slurm_task_at_its_time_limit_is_requeued_as_the_same_run(tmp_path, monkeypatch):
    """SLURM's SIGUSR2 before the limit reaches the task and its run: the run ignores it, and submitit's
    handler (here a stand-in, in the main thread, which is inside launch's proc.wait) calls checkpoint(),
    which stops the run without waiting on it (a wait there deadlocked on the Popen's own lock) and returns
    the same run for the requeue, which run_ocl.py --resume continues."""
    submitit = pytest.importorskip('submitit')
    monkeypatch.setattr(sweep, 'STOPPING', threading.Event())
    job = _sleeping_jobs(tmp_path, monkeypatch, 1)[0]
    requeued = []

    def usr2(signum, frame):  # what submitit's checkpoint_and_try_requeue does first
        requeued.append(sweep.SlurmRun().checkpoint(job, 8))

    def too_long(signum, frame):
        raise AssertionError('launch did not return: the checkpoint handler deadlocked')
    old = signal.signal(signal.SIGUSR2, usr2), signal.signal(signal.SIGALRM, too_long)

    def warn():
        child = _pids([job])[0]
        os.kill(child, signal.SIGUSR2)  # SLURM signals every process of the step
        time.sleep(0.5)
        os.kill(os.getpid(), signal.SIGUSR2)
    try:
        threading.Thread(target=warn).start()
        signal.alarm(30)
        code = sweep.launch(job, 8)
        signal.alarm(0)
    finally:
        signal.signal(signal.SIGUSR2, old[0])
        signal.signal(signal.SIGALRM, old[1])
    assert code == -signal.SIGTERM  # stopped by the checkpoint, not killed by SIGUSR2 (-12)
    again = requeued[0]
    assert isinstance(again, submitit.helpers.DelayedSubmission) and isinstance(again.function, sweep.SlurmRun)
    assert again.args == (job, 8)


SLURM_ARGS = types.SimpleNamespace(slurm_cluster='slurm', slurm_wait=False, slurm_time_min=60, slurm_cpus=4,
                                   slurm_gpus=0, slurm_parallel=8, slurm_partition='')


@pytest.fixture
def fake_executor(monkeypatch):
    """submitit.AutoExecutor's calls that run_slurm makes, recorded: each update_parameters (one per array) and
    each submission as (task id, run folder); the arrays are numbered from 101, their tasks from 0."""
    import contextlib
    submitit = pytest.importorskip('submitit')
    params, submitted, arrays = [], [], iter(range(101, 200))

    class FakeExecutor:
        def __init__(self, folder, cluster):
            self.array, self.tasks = None, 0

        def update_parameters(self, **kw):
            params.append(kw)
            self.array, self.tasks = next(arrays), 0

        def batch(self):
            return contextlib.nullcontext()

        def submit(self, fn, job, cpus):
            assert isinstance(fn, sweep.SlurmRun) and cpus == 4
            submitted.append((f'{self.array}_{self.tasks}', job.run_dir))
            self.tasks += 1
            return types.SimpleNamespace(job_id=submitted[-1][0])
    monkeypatch.setattr(submitit, 'AutoExecutor', FakeExecutor)
    return params, submitted


def test_slurm_waves_without_waiting_chain_each_array_after_the_previous_one(tmp_path, fake_executor):
    """On a real cluster the sweep submits every wave at once: each array must start after the previous one
    has ended, failed or not (afterany), or the firsts would build the offline model beside the lead."""
    params, _ = fake_executor
    jobs = sweep.plan([Path(c) for c in CELLS], 2, tmp_path, [], [])  # waves: lead, the other first, the rest
    assert sweep.run_slurm(jobs, tmp_path / '_slurm', SLURM_ARGS) == []
    deps = [p['slurm_additional_parameters'] for p in params]
    assert deps == [{}, {'dependency': 'afterany:101'}, {'dependency': 'afterany:102'}]


def fake_squeue(tmp_path, monkeypatch, script: str) -> None:
    """A squeue on PATH running the shell `script`."""
    bin_dir = tmp_path / 'bin'
    bin_dir.mkdir(exist_ok=True)
    (bin_dir / 'squeue').write_text(f'#!/bin/sh\n{script}\n')
    (bin_dir / 'squeue').chmod(0o755)
    monkeypatch.setenv('PATH', f'{bin_dir}{os.pathsep}{os.environ["PATH"]}')


def test_a_relaunch_skips_the_runs_whose_slurm_tasks_are_still_queued(tmp_path, fake_executor, monkeypatch, capsys):
    """Relaunched while its arrays wait or run, a sweep submits only the runs whose tasks squeue no longer
    lists (ended, failed, purged), after the queued arrays; a squeue that cannot answer stops it."""
    params, submitted = fake_executor
    args = [*CELLS, '--seeds', '2', '--root', str(tmp_path), '--slurm', '--slurm-cpus', '4', '--slurm-gpus', '0']
    record = tmp_path / 'table3' / '_slurm' / sweep.QUEUED
    assert sweep.main(args) == 0  # waves: the lead (array 101), the other first (102), the rest (103)
    assert json.loads(record.read_text()) == {str(run): task for task, run in submitted} and len(submitted) == 4
    lead = submitted[0][1]
    # this user's tasks: the lead's has ended, unfinished (7_0 is another sweep's)
    fake_squeue(tmp_path, monkeypatch, 'case "$*" in *--array*--user=*) printf "102_0\\n103_0\\n103_1\\n7_0\\n";; esac')
    capsys.readouterr()
    assert sweep.main(args) == 0
    out = capsys.readouterr().out
    assert '4 runs, 0 finished (skipped), 3 queued on SLURM (skipped), 1 to run' in out
    assert submitted[4:] == [('104_0', lead)] and out.count('submitted before') == 3
    assert params[-1]['slurm_additional_parameters'] == {'dependency': 'afterany:102:103'}
    queued = json.loads(record.read_text())
    assert queued[str(lead)] == '104_0' and sorted(queued.values()) == ['102_0', '103_0', '103_1', '104_0']
    fake_squeue(tmp_path, monkeypatch, 'printf "102_0\\n103_0\\n103_1\\n104_0\\n"')
    assert sweep.main([*args, '--dry-run']) == 0 and '4 queued on SLURM (skipped), 0 to run' in capsys.readouterr().out
    fake_squeue(tmp_path, monkeypatch, 'echo "slurm_load_jobs error: Unable to contact slurm controller" >&2; exit 1')
    with pytest.raises(sweep.SweepError, match=r'squeue failed \(slurm_load_jobs error: Unable to contact.*remove '):
        sweep.main(args)
    assert json.loads(record.read_text()) == queued and len(submitted) == 5  # nothing submitted, nothing lost
