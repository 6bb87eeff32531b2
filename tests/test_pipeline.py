"""End to end on the tiny protocol (configs/debug.yaml): train_offline.py, eval.py, run_ocl.py, determinism
and exact resumption after SIGKILL. The scripts run as subprocesses, exactly as a user runs them."""
import json
import os
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parents[1]


def run(*args, check=True, **kw):
    cmd = [sys.executable, *map(str, args)]
    res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=600, **kw)
    if check and res.returncode != 0:
        raise AssertionError(f'{cmd} failed:\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}')
    return res


@pytest.fixture(scope='module')
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp('cache')


def ocl(cache, run_dir, *extra, **kw):
    return run('run_ocl.py', 'configs/debug.yaml', f'cache_dir={cache}', f'run_dir={run_dir}', *extra, **kw)


def test_train_offline_then_eval(cache, tmp_path):
    a, b = tmp_path / 'a', tmp_path / 'b'
    run('train_offline.py', 'configs/debug.yaml', f'cache_dir={cache}', f'pretrain.run_dir={a}')
    run('train_offline.py', 'configs/debug.yaml', f'cache_dir={cache}', f'pretrain.run_dir={b}')
    sa, sb = (torch.load(d / 'model.pth', weights_only=True)['model'] for d in (a, b))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)  # same config and seed -> same weights
    epochs = json.loads((a / 'results.json').read_text())['epochs']
    assert all(0 <= e['active'] <= 1 for e in epochs) and ' active ' in (a / 'log.txt').read_text()
    res = run('eval.py', 'configs/debug.yaml', f'cache_dir={cache}', '--checkpoint', a / 'model.pth',
              '--out', tmp_path / 'eval.json')
    rows = json.loads((tmp_path / 'eval.json').read_text())['environments']
    assert [r['env'] for r in rows] == ['roads', 'city', 'aerial']
    assert all(0.0 <= r['max_f1'] <= 1.0 and r['sequences'] for r in rows)
    assert '| roads |' in res.stdout


def test_killed_offline_training_resumes_to_the_same_weights_and_run_ocl_asks_it_to(cache, tmp_path, monkeypatch):
    full, killed = tmp_path / 'full', tmp_path / 'killed'
    args = ['configs/debug.yaml', f'cache_dir={cache}', 'pretrain.epochs=3']
    run('train_offline.py', *args, f'pretrain.run_dir={full}')
    proc = subprocess.Popen([sys.executable, 'train_offline.py', *args, f'pretrain.run_dir={killed}'], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 300
    while proc.poll() is None and time.time() < deadline and not (killed / 'checkpoint.pth').is_file():
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)  # after its first epoch's checkpoint, before the last
    proc.wait()
    assert (killed / 'checkpoint.pth').is_file() and not (killed / 'done').exists(), 'not killed mid-training'
    from datasets.synthetic.world import GENERATOR_VERSION  # what the resume check compares with today's
    assert torch.load(killed / 'checkpoint.pth', weights_only=True)['data']['generator'] == GENERATOR_VERSION
    run('train_offline.py', *args, f'pretrain.run_dir={killed}', '--resume')
    assert 'resumed from' in (killed / 'log.txt').read_text()
    a, b = (torch.load(d / 'model.pth', weights_only=True)['model'] for d in (full, killed))
    assert all(torch.equal(a[k], b[k]) for k in a)
    # the online seed and method do not matter (every run of a setting shares the model); its own settings do
    run('train_offline.py', *args, f'pretrain.run_dir={killed}', '--resume', 'seed=5', 'method.name=er')
    bad = run('train_offline.py', *args, f'pretrain.run_dir={killed}', '--resume', 'pretrain.lr=0.5', check=False)
    assert bad.returncode != 0 and 'checkpoint.pth: --resume with a different config (changed: pretrain)' in bad.stderr
    # run_ocl.py's shared offline model is built with --resume, so a killed one goes on from its last epoch
    import run_ocl
    from utils.config import load_config
    calls = []
    monkeypatch.setattr(run_ocl.subprocess, 'run',
                        lambda cmd, **kw: calls.append(cmd) or subprocess.CompletedProcess(cmd, 0))
    monkeypatch.setattr(run_ocl, 'build_once', lambda lock, built, build: build())
    cfg = load_config(['configs/debug.yaml'], [f'cache_dir={tmp_path / "c"}'])
    run_ocl.pretrained_checkpoint(cfg, ['configs/debug.yaml'], [])
    assert calls and calls[0][1].endswith('train_offline.py') and calls[0][2] == '--resume'
    out = Path(next(a for a in calls[0] if a.startswith('pretrain.run_dir=')).split('=', 1)[1])
    out.mkdir(parents=True)
    (out / 'checkpoint.pth').write_bytes(b'damaged')  # would fail every run's --resume: dropped, a note says so
    run_ocl.pretrained_checkpoint(cfg, ['configs/debug.yaml'], [])
    assert len(calls) == 2 and not (out / 'checkpoint.pth').exists()


def test_offline_resume_refuses_a_checkpoint_of_an_older_world_generator(tmp_path):
    """The stored config cannot show a generator (or loader) bump: the checkpoint's own data record does."""
    import copy
    import train_offline
    from datasets.protocol import offline_model_settings
    from utils.config import ConfigError, load_config
    cfg = load_config(['configs/debug.yaml'], [f'cache_dir={tmp_path}'])
    data = offline_model_settings(cfg)['data']
    train_offline.check_resume(cfg, copy.deepcopy(cfg), tmp_path / 'checkpoint.pth', copy.deepcopy(data))
    train_offline.check_resume(cfg, copy.deepcopy(cfg), tmp_path / 'checkpoint.pth', None)  # an older checkpoint
    old = {**data, 'generator': data['generator'] - 1}
    with pytest.raises(ConfigError, match=r'checkpoint.pth: --resume with a different config \(changed: data '
                                          r'\(its settings, or another data root, world generator or loader '
                                          r'version\)\)'):
        train_offline.check_resume(cfg, copy.deepcopy(cfg), tmp_path / 'checkpoint.pth', old)


def test_same_seed_same_results_and_clear_errors(cache, tmp_path):
    ocl(cache, tmp_path / 'r1')
    ocl(cache, tmp_path / 'r2')
    r1, r2 = (json.loads((tmp_path / r / 'results.json').read_text()) for r in ('r1', 'r2'))
    assert r1['f1'] == r2['f1'] and len(r1['f1']) == 3 and r1['envs'] == ['roads', 'city', 'aerial']
    assert any(v > 0 for row in r1['f1'] for v in row)  # the check compares real numbers, not zeros
    for row in r1['evaluations'][-1]:  # a bootstrap 95 % interval per environment
        lo, hi = row['max_f1_ci95']
        assert 0.0 <= lo <= hi <= 1.0
    assert (tmp_path / 'r1' / 'done').is_file() and (tmp_path / 'r1' / 'config.yaml').is_file()
    bad = ocl(cache, tmp_path / 'r3', 'method.name=nope', check=False)
    assert bad.returncode != 0 and 'valid' in bad.stderr and 'oclplace' in bad.stderr
    bad = ocl(cache, tmp_path / 'r3', 'synthetic.order=[roads]', check=False)
    assert bad.returncode != 0 and 'synthetic.order' in bad.stderr and not (tmp_path / 'r3').exists()
    bad = ocl(cache, tmp_path / 'r3', 'memory.sise=3', check=False)
    assert bad.returncode != 0 and "unknown key 'memory.sise'" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1  # one line, no traceback


def test_seeds_share_one_offline_model_and_joint_trains_on_every_environment(cache, tmp_path):
    """pretrain.seed, not the run seed, keys the offline model; the joint upper bound starts from it, trains on
    all environments' training sequences before the first evaluation, and refuses a first model trained on all."""
    def offline_model(res) -> Path:
        line = next(x for x in res.stdout.splitlines() if x.startswith('offline model '))
        return Path(line[len('offline model '):].split(':')[0])

    seeds = [offline_model(ocl(cache, tmp_path / f's{k}', 'method.name=source_only', f'seed={k}')) for k in (0, 1)]
    assert seeds[0] == seeds[1]  # one offline model for both seeds
    assert json.loads((seeds[0].parent / 'results.json').read_text())['envs'] == ['roads']
    f1 = [json.loads((tmp_path / s / 'results.json').read_text())['f1'] for s in ('s0', 's1')]
    assert f1[0] == f1[1]  # source-only: the same model, evaluated the same way
    other = offline_model(ocl(cache, tmp_path / 's2', 'method.name=source_only', 'pretrain.seed=1'))
    assert other != seeds[0]
    bad = ocl(cache, tmp_path / 'j0', 'method.name=joint', 'pretrain.environments=all', check=False)
    assert bad.returncode != 0 and 'pretrain.environments' in bad.stderr
    assert offline_model(ocl(cache, tmp_path / 'j1', 'configs/table2/joint.yaml')) == seeds[0]
    res = json.loads((tmp_path / 'j1' / 'results.json').read_text())
    assert res['method'] == 'joint' and res['f1'][0] == res['f1'][-1] and res['f1'][0] != f1[0][0]
    # killed mid-fit (a mid-fit last.pth on disk), resumed: the numbers of the uninterrupted run
    killed = tmp_path / 'j2'
    cmd = [sys.executable, 'run_ocl.py', 'configs/debug.yaml', 'configs/table2/joint.yaml', f'cache_dir={cache}',
           f'run_dir={killed}', 'ocl.ckpt_every=20']
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    assert kill_at_checkpoint(proc, killed, lambda ck: ck['method']['extra']['fit'] is not None), \
        'the fit ended before it could be killed'
    ocl(cache, killed, 'configs/table2/joint.yaml', 'ocl.ckpt_every=20', '--resume')
    assert json.loads((killed / 'results.json').read_text())['f1'] == res['f1']
    assert 'joint: fit resumed at step 20' in (killed / 'log.txt').read_text()


def kill_at_checkpoint(proc: subprocess.Popen, run_dir: Path, when) -> bool:
    """SIGKILL `proc` once its last.pth satisfies `when(checkpoint)`; False if it ended first (or in 300 s)."""
    last, deadline = run_dir / 'checkpoints' / 'last.pth', time.time() + 300
    while proc.poll() is None and time.time() < deadline:
        if last.is_file():
            try:
                ck = torch.load(last, weights_only=True)
            except (RuntimeError, EOFError, OSError):
                ck = None  # being replaced
            if ck is not None and when(ck):
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait()
                return True
        time.sleep(0.02)
    proc.wait()
    return False


def test_resume_after_sigkill_gives_identical_matrix(cache, tmp_path):
    full = tmp_path / 'full'
    ocl(cache, full, 'method.name=oclplace', 'ocl.ckpt_every=2')
    killed = tmp_path / 'killed'
    cmd = [sys.executable, 'run_ocl.py', 'configs/debug.yaml', f'cache_dir={cache}', f'run_dir={killed}',
           'method.name=oclplace', 'ocl.ckpt_every=2']
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    mid_env = kill_at_checkpoint(proc, killed, lambda ck: ck['progress']['env'] == 1 and ck['progress']['pos'] > 0)
    assert mid_env, 'the run ended before it could be killed mid-environment'
    assert not (killed / 'results.json').exists()
    bad = ocl(cache, killed, 'method.name=oclplace', 'ocl.ckpt_every=2', 'memory.size=30', '--resume', check=False)
    assert bad.returncode != 0 and 'different config (changed: memory.size: ' in bad.stderr
    stale = killed / 'checkpoints' / '.last.pth.x1y2z3.tmp'  # as a SIGKILL mid-write leaves it
    stale.write_bytes(b'partial')
    live = killed / 'checkpoints' / f'.env2_eval.json.{os.getpid()}.a1b2.tmp'  # a writer that still runs
    live.write_bytes(b'being written')
    dead = killed / f'.results.json.{proc.pid}.c3d4.tmp'  # named by the killed run itself
    dead.write_bytes(b'partial')
    ocl(cache, killed, 'method.name=oclplace', 'ocl.ckpt_every=2', '--resume')
    assert not stale.exists() and not dead.exists() and live.exists()
    a, b = (json.loads((d / 'results.json').read_text()) for d in (full, killed))
    assert a['f1'] == b['f1'] and a['recall_at_1'] == b['recall_at_1']
    assert a['mechanisms'] == b['mechanisms']  # counters are part of the checkpointed state
    assert [m['env'] for m in a['mechanisms']] == ['city', 'aerial'] and a['mechanisms'][0]['frames'] > 0
    assert all(m['anchors'] > 0 and m['forget_passes'] > 0 for m in a['mechanisms'])
    assert 'resumed at environment 1' in (killed / 'log.txt').read_text()
    # killed after its last checkpoint, before results.json and `done` (written in that order, so a `done`
    # always has its results): a resume writes both again, the same numbers
    (killed / 'done').unlink()
    (killed / 'results.json').unlink()
    ocl(cache, killed, 'method.name=oclplace', 'ocl.ckpt_every=2', '--resume')
    again = json.loads((killed / 'results.json').read_text())
    assert (killed / 'done').is_file() and again['f1'] == a['f1'] and again['mechanisms'] == a['mechanisms']
    # an online-protocol checkpoint evaluates on the network, images, protocol and world it was trained with
    res = run('eval.py', f'cache_dir={cache}', '--checkpoint', killed / 'checkpoints' / 'env2.pth')
    assert 'evaluating on the protocol stored in env2.pth: synthetic (roads, city, aerial)' in res.stdout
    rows = json.loads((killed / 'checkpoints' / 'env2_eval.json').read_text())['environments']
    assert [r['max_f1'] for r in rows] == b['f1'][-1]  # the run's own last row
    # overrides still apply on top of the stored protocol
    run('eval.py', f'cache_dir={cache}', '--checkpoint', killed / 'checkpoints' / 'env2.pth', 'synthetic.order=[city]',
        '--out', tmp_path / 'eval.json')
    assert [r['env'] for r in json.loads((tmp_path / 'eval.json').read_text())['environments']] == ['city']


def test_num_threads_caps_torch_and_the_blas_pools_of_numpy_and_scipy():
    # numpy and scipy each load their own OpenBLAS; a sweep worker given one core must not run 2-thread BLAS,
    # and stream_blas_limits runs them on one thread whatever num_threads says (then restores them).
    script = '\n'.join([
        'import json, torch',
        'from threadpoolctl import threadpool_info, threadpool_limits',
        'from utils.runtime import set_threads, stream_blas_limits',
        'threadpool_limits(2, user_api="blas")  # as on a 2-core machine, whatever this one has',
        'def blas(): return [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]',
        'before = blas()',
        'with stream_blas_limits(): stream = blas()',
        'after = blas()',
        'set_threads(1)',
        'print(json.dumps([before, stream, after, blas(), torch.get_num_threads()]))'])
    before, stream, after, capped, torch_threads = json.loads(run('-c', script).stdout)
    assert len(before) >= 2 and set(before) == {2}  # numpy's and scipy's pools, both loaded by utils.runtime
    assert set(stream) == {1} and after == before
    assert set(capped) == {1} and torch_threads == 1


def test_run_ocl_streams_with_single_threaded_blas(cache, tmp_path):
    # num_threads=0 leaves the BLAS pools at 2 threads; every online step must still see 1 (utils/runtime.py).
    script = '\n'.join([
        'import json, sys',
        'from threadpoolctl import threadpool_info, threadpool_limits',
        'threadpool_limits(2, user_api="blas")',
        'import methods.base, run_ocl',
        'seen, observe = set(), methods.base.Method.observe',
        'def spy(self, frames):',
        '    seen.update(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")',
        '    return observe(self, frames)',
        'methods.base.Method.observe = spy',
        'run_ocl.main(sys.argv[1:])',
        'print(json.dumps(sorted(seen)))'])
    res = run('-c', script, 'configs/debug.yaml', f'cache_dir={cache}', f'run_dir={tmp_path / "run"}',
              'num_threads=0', 'synthetic.order=[roads, city]')
    assert json.loads(res.stdout.strip().splitlines()[-1]) == [1]


def test_concurrent_runs_train_the_shared_offline_model_once(tmp_path, monkeypatch):
    # Methods of one sweep share the offline model; two runs that start together must not both train it.
    import run_ocl
    from utils.config import load_config
    cfg = load_config(['configs/debug.yaml'], [f'cache_dir={tmp_path}'])
    trainings = []

    def fake_train_offline(cmd, **kw):
        trainings.append(cmd)
        out = Path(next(a for a in cmd if a.startswith('pretrain.run_dir=')).split('=', 1)[1])
        time.sleep(0.3)  # the other run arrives meanwhile
        out.mkdir(parents=True)
        (out / 'done').write_text('ok\n')
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(run_ocl.subprocess, 'run', fake_train_offline)
    with ThreadPoolExecutor(2) as pool:
        paths = list(pool.map(lambda _: run_ocl.pretrained_checkpoint(cfg, ['configs/debug.yaml'], []), range(2)))
    assert len(trainings) == 1 and paths[0] == paths[1]



def test_results_name_the_code_that_started_the_run(tmp_path, monkeypatch):
    # A run that outlives a commit (a long sweep, a resumed run) is stamped with the revision it started on.
    import run_ocl
    from utils.config import load_config
    cfg = load_config(['configs/debug.yaml'], [])
    monkeypatch.setattr(run_ocl, 'git_revision', lambda: 'later')
    progress = {'f1': [[0.5, 0.4], [0.6, 0.5]], 'r1': [[0.5, 0.4], [0.6, 0.5]], 'rows': [[{'env': 'roads'},
                {'env': 'city'}]] * 2, 'mechanisms': [], 'git': 'started'}
    run_ocl.write_results(tmp_path, cfg, progress, time.time())
    res = json.loads((tmp_path / 'results.json').read_text())
    assert res['git'] == 'started'
    # the scalars the tables print, by hand: mF1 = mean of the last row (.6 + .5) / 2; F = the best roads
    # score before the last step (.5, step 0) minus the final .6
    assert res['mf1'] == pytest.approx(0.55) and res['forgetting'] == pytest.approx(-0.1)
    del progress['git']  # a checkpoint of an older run_ocl.py: the revision at the end
    run_ocl.write_results(tmp_path, cfg, progress, time.time())
    assert json.loads((tmp_path / 'results.json').read_text())['git'] == 'later'


def test_done_is_written_after_the_results_so_a_done_run_always_has_them(tmp_path, monkeypatch):
    import run_ocl
    from utils.config import load_config
    cfg = load_config(['configs/debug.yaml'], [])
    progress = {'f1': [[0.5, 0.4], [0.6, 0.5]], 'r1': [[0.5, 0.4], [0.6, 0.5]], 'rows': [[{'env': 'roads'},
                {'env': 'city'}]] * 2, 'mechanisms': [], 'git': 'g'}

    def full_disk(path, data):
        raise OSError(28, 'No space left on device')
    monkeypatch.setattr(run_ocl, 'atomic_write_json', full_disk)
    with pytest.raises(OSError):
        run_ocl.write_results(tmp_path, cfg, progress, time.time())
    assert not (tmp_path / 'done').exists()  # a relaunch resumes it rather than skip a run without results


def test_results_name_the_machine_that_started_the_run(tmp_path):
    # AVX-512 and AVX2 kernels give other last bits, so a record says where it was made.
    import run_ocl
    from utils.config import load_config
    from utils.runtime import machine
    here = machine()
    assert here['cores'] >= 1 and here['cpu'] and here['torch_cpu'] in ('DEFAULT', 'AVX2', 'AVX512', 'ZVECTOR',
                                                                        'VSX', 'SVE256', 'SVE')
    assert all(isinstance(f, str) for f in here['numpy_simd'])
    cfg = load_config(['configs/debug.yaml'], [])
    progress = {'f1': [[0.5, 0.4], [0.6, 0.5]], 'r1': [[0.5, 0.4], [0.6, 0.5]],
                'rows': [[{'env': 'roads'}, {'env': 'city'}]] * 2, 'mechanisms': [], 'git': 'g',
                'machine': {'cpu': 'where it started'}}
    run_ocl.write_results(tmp_path, cfg, progress, time.time())
    assert json.loads((tmp_path / 'results.json').read_text())['machine'] == {'cpu': 'where it started'}
    del progress['machine']  # a checkpoint of an older run_ocl.py: this machine
    run_ocl.write_results(tmp_path, cfg, progress, time.time())
    assert json.loads((tmp_path / 'results.json').read_text())['machine'] == here


def test_offline_model_key_follows_what_changes_its_numbers(tmp_path, monkeypatch):
    # Thread count and memory layout change the model (sum order), so they key the cache; a sweep worker's own
    # thread count does not when pretrain.num_threads fixes the offline training's.
    import run_ocl
    from utils.config import load_config
    from utils.runtime import usable_cores
    started = []

    def fake_train_offline(cmd, **kw):
        started.append(cmd)
        out = Path(next(a for a in cmd if a.startswith('pretrain.run_dir=')).split('=', 1)[1])
        out.mkdir(parents=True)
        (out / 'done').write_text('ok\n')
        return subprocess.CompletedProcess(cmd, 0)

    monkeypatch.setattr(run_ocl.subprocess, 'run', fake_train_offline)

    def key(*overrides: str) -> str:
        cfg = load_config(['configs/debug.yaml'], [f'cache_dir={tmp_path}', *overrides])
        return run_ocl.pretrained_checkpoint(cfg, ['configs/debug.yaml'], list(overrides)).parent.name

    fixed = key('pretrain.num_threads=2', 'num_threads=2')
    assert key('pretrain.num_threads=2', 'num_threads=1') == fixed and len(started) == 1
    assert started[0][-1] == 'num_threads=2'  # the offline training's count, after the run's overrides
    assert key('pretrain.num_threads=1', 'num_threads=2') != fixed
    nchw = key('pretrain.num_threads=0', 'num_threads=1', 'channels_last=false')
    cores = usable_cores()
    assert nchw != fixed and started[-1][-1] == f'num_threads={cores}'  # 0: every usable core, not the worker's
    assert key('pretrain.num_threads=0', 'num_threads=2', 'channels_last=false') == nchw
    assert key(f'pretrain.num_threads={cores}', 'channels_last=false') == nchw
    from datasets.synthetic import world
    monkeypatch.setattr(world, 'GENERATOR_VERSION', world.GENERATOR_VERSION + 1)  # a new world generator
    assert key('pretrain.num_threads=2', 'num_threads=2') != fixed


def test_offline_training_uses_pretrain_num_threads(tmp_path):
    run('train_offline.py', 'configs/debug.yaml', f'cache_dir={tmp_path / "cache"}', 'synthetic.order=[roads]',
        f'pretrain.run_dir={tmp_path / "pre"}', 'pretrain.epochs=0', 'pretrain.kmeans_init=false',
        'pretrain.num_threads=1', 'num_threads=2')
    assert ' threads=1 ' in (tmp_path / 'pre' / 'log.txt').read_text()


# ==== bad input: one line naming the key or the file, before any work ====

@pytest.fixture
def debug_model(tmp_path):
    """A debug-size model.pth as train_offline.py writes it (weights and config), without training."""
    from models.bevplace import build_model
    from utils.config import load_config
    from utils.io import atomic_torch_save
    cfg = load_config(['configs/debug.yaml'])
    path = tmp_path / 'model.pth'
    atomic_torch_save(path, {'model': build_model(cfg['model']).state_dict(), 'config': cfg})
    return path


def truncated(path: Path, out: Path) -> Path:
    out.write_bytes(path.read_bytes()[:1000])
    return out


def test_truncated_checkpoint_is_one_line_naming_the_file(debug_model, tmp_path):
    bad = run('eval.py', 'configs/debug.yaml', '--checkpoint', truncated(debug_model, tmp_path / 't.pth'), check=False)
    assert bad.returncode == 1 and bad.stderr.count('\n') == 1, bad.stderr
    assert bad.stderr.startswith(f'error: {tmp_path / "t.pth"}: cannot be read')


def test_checkpoint_errors_name_the_file_and_leave_nothing_behind(debug_model, tmp_path):
    import eval as eval_script
    import run_ocl
    import train_offline
    from utils.io import CheckpointError, atomic_torch_save
    foreign = tmp_path / 'foreign.pth'
    atomic_torch_save(foreign, {'model': torch.load(debug_model, weights_only=True)['model'], 'config': {'foo': 1}})
    with pytest.raises(CheckpointError, match=r'foreign\.pth: its config is not a config of this repository'):
        eval_script.main(['configs/debug.yaml', '--checkpoint', str(foreign)])
    run_dir, pre_dir = tmp_path / 'run', tmp_path / 'pre'
    with pytest.raises(CheckpointError, match=r'/nope\.pth: checkpoint not found'):
        run_ocl.main(['configs/debug.yaml', f'run_dir={run_dir}', 'pretrain.checkpoint=/nope.pth'])
    with pytest.raises(CheckpointError, match=r'/nope\.pth: checkpoint not found'):
        train_offline.main(['configs/debug.yaml', f'pretrain.run_dir={pre_dir}', '--init', '/nope.pth'])
    assert not run_dir.exists() and not pre_dir.exists()
    (run_dir / 'checkpoints').mkdir(parents=True)
    truncated(debug_model, run_dir / 'checkpoints' / 'last.pth')
    with pytest.raises(CheckpointError, match=r'last\.pth: cannot be read'):
        run_ocl.main(['configs/debug.yaml', f'run_dir={run_dir}', '--resume'])
    truncated(debug_model, tmp_path / 'checkpoint.pth')
    with pytest.raises(CheckpointError, match=r'checkpoint\.pth: cannot be read'):
        train_offline.main(['configs/debug.yaml', f'pretrain.run_dir={tmp_path}', '--resume'])
    (run_dir / 'checkpoints' / 'last.pth').write_bytes(debug_model.read_bytes())  # a train_offline.py file
    with pytest.raises(CheckpointError, match=r'last\.pth: not a checkpoint of the expected kind \(missing method'):
        run_ocl.main(['configs/debug.yaml', f'run_dir={run_dir}', '--resume'])
    atomic_torch_save(run_dir / 'checkpoints' / 'last.pth', {'method': {}, 'rng': {}, 'progress': {}, 'config': {}})
    with pytest.raises(CheckpointError, match=r'last\.pth: written by an older run_ocl\.py \(checkpoint format 1'):
        run_ocl.main(['configs/debug.yaml', f'run_dir={run_dir}', '--resume'])  # memories of another layout
    assert sorted(p.name for p in run_dir.iterdir()) == ['checkpoints']  # no config.yaml, no log.txt


def test_config_errors_come_before_the_run_folder(tmp_path):
    import run_ocl
    from utils.config import ConfigError
    with pytest.raises(ConfigError, match='unknown method'):
        run_ocl.main(['configs/debug.yaml', f'run_dir={tmp_path / "run"}', 'method.name=nope'])
    with pytest.raises(ConfigError, match="'memory.size' must be >= 2 and even"):
        run_ocl.main(['configs/debug.yaml', f'run_dir={tmp_path / "run"}', 'memory.size=5'])
    one = tmp_path / 'one.yaml'
    one.write_text('synthetic: {order: [roads]}\n')
    with pytest.raises(ConfigError) as e:  # run_ocl's own check names the file that set the key, too
        run_ocl.main(['configs/debug.yaml', str(one), f'run_dir={tmp_path / "run"}'])
    assert str(e.value).startswith(f'{one.resolve()}: key synthetic.order: the protocol needs two or more'), e.value
    assert not (tmp_path / 'run').exists()


def test_bad_output_arguments_fail_before_the_work(tmp_path):
    import eval as eval_script
    import prepare
    (tmp_path / 'a.pth').write_bytes(b'x')
    with pytest.raises(ValueError, match=r'--out .*a\.pth is a file, not a folder'):  # before the evaluation
        eval_script.main(['configs/debug.yaml', '--checkpoint', str(tmp_path / 'a.pth'),
                          '--out', str(tmp_path / 'a.pth' / 'e.json')])
    with pytest.raises(ValueError, match='--out writes the statistics of --stats: add --stats'):
        prepare.main(['configs/debug.yaml', '--out', str(tmp_path / 's.json')])
    res = subprocess.run([sys.executable, 'bench.py', '--only', ',', '--out', str(tmp_path / 'b.json')], cwd=REPO,
                         capture_output=True, text=True)
    assert res.returncode != 0 and "--only ',': unknown or no section(s)" in res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a.pth']
    import demo
    with pytest.raises(SystemExit) as e:  # make demo's script takes no arguments: one it ignored ran the demo
        demo.main(['--bogus'])
    assert e.value.code == 2


def test_files_and_folders_a_run_needs_are_checked_before_its_run_folder(tmp_path):
    import run_ocl
    import train_offline
    from datasets.base import DatasetError
    from utils.config import ConfigError
    from utils.io import CheckpointError
    run, pre = tmp_path / 'run', tmp_path / 'pre'
    with pytest.raises(CheckpointError, match=r'/nope\.pth: checkpoint not found'):  # read only when pre-training
        run_ocl.main(['configs/debug.yaml', f'run_dir={run}', 'model.imagenet=/nope.pth'])
    with pytest.raises(CheckpointError, match=r'/nope\.pth: checkpoint not found'):
        train_offline.main(['configs/debug.yaml', f'pretrain.run_dir={pre}', 'model.imagenet=/nope.pth'])
    (tmp_path / 'data').mkdir()  # a data root without the datasets
    with pytest.raises(DatasetError, match=r'data/kitti: dataset folder not found'):
        run_ocl.main([f'run_dir={run}', 'protocol=real', f'real.data_root={tmp_path / "data"}'])
    with pytest.raises(DatasetError, match=r'data/kitti: dataset folder not found'):
        run_ocl.main([f'run_dir={run}', 'protocol=real', f'real.data_root={tmp_path / "data"}',
                      'method.name=scan_context'])
    with pytest.raises(DatasetError, match=r'data/kitti: dataset folder not found'):
        train_offline.main([f'pretrain.run_dir={pre}', 'protocol=real', f'real.data_root={tmp_path / "data"}'])
    assert not run.exists() and not pre.exists()
    # A run in progress (last.pth, no done) is not started over without --resume: that would overwrite it.
    (run / 'checkpoints').mkdir(parents=True)
    (run / 'checkpoints' / 'last.pth').write_bytes(b'a checkpoint')
    (run / 'config.yaml').write_text('seed: 0\n')
    with pytest.raises(ConfigError, match=r'holds an unfinished run .*last\.pth\): add --resume to continue it'):
        run_ocl.main(['configs/debug.yaml', f'run_dir={run}'])
    assert (run / 'checkpoints' / 'last.pth').read_bytes() == b'a checkpoint'
    assert (run / 'config.yaml').read_text() == 'seed: 0\n' and not (run / 'log.txt').exists()


def test_failures_and_ctrl_c_are_one_line(capsys, monkeypatch):
    from utils.runtime import script_main

    def disk_full():
        raise OSError(28, 'No space left on device', 'runs/x/results.json')

    def ctrl_c():
        raise KeyboardInterrupt

    with pytest.raises(SystemExit) as e:
        script_main(disk_full)
    assert e.value.code == "error: [Errno 28] No space left on device: 'runs/x/results.json'"
    with pytest.raises(SystemExit) as e:
        script_main(ctrl_c)
    assert e.value.code == 130 and capsys.readouterr().err == 'interrupted (Ctrl-C)\n'
    monkeypatch.setenv('OCLPLACE_DEBUG', '1')  # the full traceback, for a ValueError that is a bug
    with pytest.raises(OSError, match='No space left'):
        script_main(disk_full)


def test_ctrl_c_of_a_script_exits_130_without_traceback(cache, tmp_path):
    # So many epochs that the run cannot end before the signal lands: with 50, one fresh-clone run on idle
    # cores exited 0 with nothing on stderr, as when Popen.send_signal skips a process that has already ended
    cmd = [sys.executable, 'train_offline.py', 'configs/debug.yaml', f'cache_dir={cache}',
           f'pretrain.run_dir={tmp_path}', 'pretrain.epochs=100000']
    # A shell's background job inherits SIGINT ignored, and Python then never raises KeyboardInterrupt:
    # start the script with the default disposition, as a terminal would.
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.time() + 120
        while 'epoch' not in ((tmp_path / 'log.txt').read_text() if (tmp_path / 'log.txt').is_file() else ''):
            assert proc.poll() is None and time.time() < deadline
            time.sleep(0.05)
        assert proc.poll() is None, 'the run ended before the signal'
        proc.send_signal(signal.SIGINT)
        rc, err = proc.wait(120), proc.stderr.read()
    finally:
        proc.kill()  # never leave a 100 000-epoch run behind a failed assertion
        proc.wait()
    assert (rc, err) == (130, 'interrupted (Ctrl-C)\n')  # a failure shows what the script printed instead


def holder(folder: Path) -> subprocess.Popen:
    """A process that holds the folder's lock until it is killed."""
    proc = subprocess.Popen([sys.executable, '-c', 'import sys; from utils.locks import hold_folder; '
                             'hold_folder(sys.argv[1], "holder.py"); print("held", flush=True); sys.stdin.read()',
                             str(folder)], cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == 'held\n'
    return proc


def test_a_busy_run_folder_stops_a_second_run(tmp_path):
    import run_ocl
    from utils.locks import FolderBusy, hold_folder
    proc = holder(tmp_path / 'run')
    try:
        with pytest.raises(FolderBusy, match=rf'run is in use by pid {proc.pid} \(holder.py\)'):
            run_ocl.main(['configs/debug.yaml', f'run_dir={tmp_path / "run"}'])
        assert not (tmp_path / 'run' / 'config.yaml').exists() and not (tmp_path / 'run' / 'log.txt').exists()
    finally:
        proc.kill()
        proc.wait()
    hold_folder(tmp_path / 'run', 'test')  # free again once the holder is gone, however it ended
    hold_folder(tmp_path / 'run', 'test')  # and re-entrant: a second start_run in this process is no rival


def test_folder_holder_names_a_live_holder_and_sweep_clean_keeps_its_folder(tmp_path):
    import sweep
    from utils.locks import folder_holder
    run_dir = tmp_path / 'runs' / 'clean' / 'debug' / 's0'
    assert folder_holder(run_dir) is None  # no folder, no lock
    proc = holder(run_dir)
    try:
        assert folder_holder(run_dir) == f'pid {proc.pid} (holder.py)'
        assert sweep.main(['configs/debug.yaml', '--seeds', '1', '--name', 'clean', '--root', str(tmp_path / 'runs'),
                           '--clean']) == 0
        assert run_dir.is_dir()  # in progress, not incomplete: --clean leaves it
    finally:
        proc.kill()
        proc.wait()
    assert folder_holder(run_dir) is None


def alive(pid: int) -> bool:
    try:
        return 'State:\tZ' not in Path(f'/proc/{pid}/status').read_text()  # a zombie has ended
    except FileNotFoundError:
        return False


def test_sigkill_of_run_ocl_ends_its_pre_training_child(cache, tmp_path):
    cmd = [sys.executable, 'run_ocl.py', 'configs/debug.yaml', f'cache_dir={cache}', f'run_dir={tmp_path}',
           'seed=11', 'pretrain.epochs=100']  # a pre-training of its own, long enough to be killed in
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = next(line for line in proc.stdout if 'running train_offline.py into' in line)
    lock = Path(line.rsplit(' into ', 1)[1].strip()) / '.lock'
    deadline = time.time() + 120
    while not (lock.is_file() and lock.read_text().startswith('pid')):
        assert time.time() < deadline
        time.sleep(0.05)
    child = int(lock.read_text().split()[1])
    proc.kill()
    proc.wait()
    deadline = time.time() + 30
    while alive(child):
        assert time.time() < deadline, 'train_offline.py outlived its killed parent'
        time.sleep(0.05)


def test_resume_takes_keys_added_since_the_checkpoint_at_their_defaults(tmp_path, capsys):
    """A checkpoint whose stored config lacks a key added to default.yaml since (here
    loop_closure.kiss_icp.max_points_per_voxel) resumes with the same settings; one naming a key this
    repository no longer has stops with a line naming it, and a changed value still stops the resume."""
    import run_ocl
    from utils.config import ConfigError, load_config
    from utils.io import CheckpointError
    cfg = load_config(['configs/debug.yaml'], [f'run_dir={tmp_path}'])
    last = tmp_path / 'checkpoints' / 'last.pth'
    last.parent.mkdir()

    def write(config):
        torch.save({'format': run_ocl.CHECKPOINT_FORMAT, 'method': {}, 'rng': {}, 'progress': {}, 'config': config},
                   last)
    old = json.loads(json.dumps(cfg))
    del old['loop_closure']['kiss_icp']['max_points_per_voxel']
    write(old)
    assert run_ocl.check_before_work(cfg, resume=True)['config'] == old
    old['loop_closure']['retired_key'] = 1
    write(old)
    with pytest.raises(CheckpointError, match=r"last.pth: written with settings .*'loop_closure.retired_key'"):
        run_ocl.check_before_work(cfg, resume=True)
    del old['loop_closure']['retired_key']
    moved = {**old, 'run_dir': '/elsewhere/run', 'cache_dir': '/elsewhere/cache'}  # a run folder or cache moved
    write(moved)
    assert run_ocl.check_before_work(cfg, resume=True)['config'] == moved
    # another method's default changed since (a later commit), and the SLAM block: not read by this run
    other = {**old, 'methods': {**old['methods'], 'lwf': {**old['methods']['lwf'], 'weight': 1.0}},
             'loop_closure': {**old['loop_closure'], 'top_k': 99}}
    write(other)
    assert run_ocl.check_before_work(cfg, resume=True)['config'] == other
    old['memory']['size'] = 30
    write(old)
    with pytest.raises(ConfigError, match=r'different config \(changed: memory\.size: 30 -> 24\)'):
        run_ocl.check_before_work(cfg, resume=True)
    write(None)  # a hand-made or foreign checkpoint without a config: nothing to compare, no resume
    with pytest.raises(CheckpointError, match=r'last.pth: holds no config to compare'):
        run_ocl.check_before_work(cfg, resume=True)
    old['memory']['size'] = cfg['memory']['size']
    write({**old, 'num_threads': 7})  # free to differ (another machine), but said: the sums change order
    run_ocl.check_before_work(cfg, resume=True)
    assert f"ran with num_threads=7, resumed with {cfg['num_threads']}" in capsys.readouterr().err


def test_resume_refuses_a_checkpoint_of_another_world_generator(tmp_path, capsys):
    """run_ocl.py's checkpoints keep their data record: the same config with a new generator (or loader)
    version would resume on other images; one written before the record was kept resumes as before."""
    import run_ocl
    from datasets.protocol import data_record, environment_names
    from utils.config import load_config
    from utils.io import CheckpointError
    cfg = load_config(['configs/debug.yaml'], [f'run_dir={tmp_path}'])
    last = tmp_path / 'checkpoints' / 'last.pth'
    last.parent.mkdir()
    data = data_record(cfg, environment_names(cfg))
    for record in (data, None):
        torch.save({'format': run_ocl.CHECKPOINT_FORMAT, 'method': {}, 'rng': {}, 'progress': {}, 'config': cfg,
                    **({'data': record} if record else {})}, last)
        assert run_ocl.check_before_work(cfg, resume=True)['config'] == cfg
        assert ('holds no data record' in capsys.readouterr().err) == (record is None)  # said, not refused
    torch.save({'format': run_ocl.CHECKPOINT_FORMAT, 'method': {}, 'rng': {}, 'progress': {}, 'config': cfg,
                'data': {**data, 'generator': data['generator'] - 1}}, last)
    with pytest.raises(CheckpointError, match=rf"last.pth: its environments' data came from another data root, world "
                                              rf"generator or loader version \(generator: {data['generator'] - 1} -> "
                                              rf"{data['generator']}\); rerun without --resume"):
        run_ocl.check_before_work(cfg, resume=True)


def test_resume_refuses_a_relative_data_root_read_from_another_working_directory(tmp_path, monkeypatch):
    """real.data_root=data names <cwd>/data: the data record keeps it absolute, so a resume from another
    directory (other files under the same words) is refused by run_ocl and train_offline, and the offline
    model's key differs; a checkpoint that kept the root as typed (before it was made absolute) resumes from
    its own directory, as it did; an absolute root keeps its words (and so its offline model's key)."""
    import copy
    import run_ocl
    import train_offline
    from datasets.protocol import data_record, environment_names, offline_model_settings
    from utils.config import ConfigError, load_config
    from utils.io import CheckpointError
    cfg = load_config(['configs/debug.yaml'], [f'run_dir={tmp_path / "run"}', 'protocol=real', 'real.data_root=data'])
    (tmp_path / 'a').mkdir()
    (tmp_path / 'b').mkdir()
    monkeypatch.chdir(tmp_path / 'a')
    data, key = data_record(cfg, environment_names(cfg)), offline_model_settings(cfg)
    assert data['root'] == str(tmp_path / 'a' / 'data')
    last = tmp_path / 'run' / 'checkpoints' / 'last.pth'
    last.parent.mkdir(parents=True)
    for root in (data['root'], 'data'):  # as written now, and as written before (the root as typed)
        torch.save({'format': run_ocl.CHECKPOINT_FORMAT, 'method': {}, 'rng': {}, 'progress': {}, 'config': cfg,
                    'data': {**data, 'root': root}}, last)
        run_ocl.check_before_work(cfg, resume=True)
        train_offline.check_resume(cfg, copy.deepcopy(cfg), last, {**key['data'], 'root': root})
    monkeypatch.chdir(tmp_path / 'b')
    assert offline_model_settings(cfg) != key
    torch.save({'format': run_ocl.CHECKPOINT_FORMAT, 'method': {}, 'rng': {}, 'progress': {}, 'config': cfg,
                'data': data}, last)
    with pytest.raises(CheckpointError, match=r"another data root, world generator or loader version \(root: .*a/data "
                                              r"-> .*b/data\)"):
        run_ocl.check_before_work(cfg, resume=True)
    with pytest.raises(ConfigError, match=r'changed: data \(its settings, or another data root'):
        train_offline.check_resume(cfg, copy.deepcopy(cfg), last, key['data'])
    absolute = load_config([str(REPO / 'configs/debug.yaml')], ['protocol=real', 'real.data_root=/data/x'])
    assert data_record(absolute, environment_names(absolute))['root'] == '/data/x'


def test_a_run_finished_by_another_process_while_this_one_waited_for_the_folder(tmp_path, monkeypatch, capsys):
    """The done check before the lock saw nothing; a second launcher got the folder after the first finished:
    nothing of the finished run is touched (its config.yaml and log stay), for a method and for Scan Context."""
    import run_ocl

    def hold_folder(folder, script):  # the other process finished while this one waited for the lock
        folder.mkdir(parents=True, exist_ok=True)
        (folder / 'done').write_text('ok\n')
        (folder / 'log.txt').write_text('the finished run\n')
    monkeypatch.setattr('utils.runtime.hold_folder', hold_folder)
    monkeypatch.setattr(run_ocl, 'load_environments', lambda cfg: pytest.fail('went on with the run'))
    monkeypatch.setattr(run_ocl, 'load_scan_contexts', lambda cfg: pytest.fail('went on with the run'))
    for method in ('oclplace', 'scan_context'):
        run = tmp_path / method
        run_ocl.main(['configs/debug.yaml', f'run_dir={run}', f'cache_dir={tmp_path / "cache"}',
                      f'method.name={method}'])
        assert 'was finished by another process meanwhile' in capsys.readouterr().out
        assert (run / 'log.txt').read_text() == 'the finished run\n' and not (run / 'config.yaml').exists()


def test_seeding_fixes_the_cublas_workspace_but_keeps_a_users_own(monkeypatch):
    # cuBLAS is deterministic only with a fixed workspace, read at its first use (GPU runs; harmless on CPU)
    from utils.seed import seed_everything
    monkeypatch.delenv('CUBLAS_WORKSPACE_CONFIG', raising=False)
    seed_everything(0)
    assert os.environ['CUBLAS_WORKSPACE_CONFIG'] == ':4096:8'
    monkeypatch.setenv('CUBLAS_WORKSPACE_CONFIG', ':16:8')
    seed_everything(0)
    assert os.environ['CUBLAS_WORKSPACE_CONFIG'] == ':16:8'


def test_a_finished_run_is_left_alone_and_other_settings_given_for_it_are_an_error(tmp_path, capsys):
    import run_ocl
    from utils.config import ConfigError, load_config, save_config
    run = tmp_path / 'run'
    args = ['configs/debug.yaml', f'run_dir={run}', f'cache_dir={tmp_path / "cache"}']
    run.mkdir()
    save_config(load_config(['configs/debug.yaml'], args[1:]), run / 'config.yaml')  # as start_run saves it
    (run / 'done').write_text('ok\n')
    run_ocl.main(args + ['num_threads=2'])  # threads, device and folders may differ: the same run
    out = capsys.readouterr()
    assert 'is finished already' in out.out and out.err == ''
    with pytest.raises(ConfigError, match=r"config.yaml: a finished run made with other settings \(method.name: "
                                          r"'oclplace' -> 'er'; seed: 0 -> 7\); use another run_dir"):
        run_ocl.main(args + ['seed=7', 'method.name=er'])  # a user would believe seed 7 of ER ran
    # a value that a file or a default changed since (a later commit): a note, and the run stays finished
    (tmp_path / 'delta.yaml').write_text('methods: {oclplace: {gamma_s: 9.0}}\n')
    run_ocl.main(['configs/debug.yaml', str(tmp_path / 'delta.yaml'), *args[1:]])
    out = capsys.readouterr()
    assert 'is finished already' in out.out
    assert 'finished with other settings than these files give now (methods.oclplace.gamma_s: ' in out.err
    assert sorted(p.name for p in run.iterdir()) == ['config.yaml', 'done'] and not (tmp_path / 'cache').exists()


def test_train_offline_never_starts_over_a_trained_model_and_names_the_folder_key(tmp_path):
    import train_offline
    from utils.config import ConfigError
    pre = tmp_path / 'pre'
    pre.mkdir()
    (pre / 'checkpoint.pth').write_bytes(b'a checkpoint')
    args = ['configs/debug.yaml', f'pretrain.run_dir={pre}', f'cache_dir={tmp_path / "cache"}']
    with pytest.raises(ConfigError, match=r'pre holds an unfinished training .*checkpoint\.pth\): add --resume'):
        train_offline.main(args)
    (pre / 'done').write_text('ok\n')
    with pytest.raises(ConfigError, match=r'pre holds a trained model .*: add --resume to continue it \(to more'):
        train_offline.main(args)
    assert sorted(p.name for p in pre.iterdir()) == ['checkpoint.pth', 'done']
    with pytest.raises(ConfigError, match=r"command line: key run_dir is run_ocl\.py's run folder; train_offline\.py "
                                          r"writes to pretrain\.run_dir"):
        train_offline.main(['configs/debug.yaml', f'run_dir={tmp_path / "other"}'])
    assert not (tmp_path / 'other').exists() and not (tmp_path / 'cache').exists()
