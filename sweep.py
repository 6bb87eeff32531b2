"""Run a list of configs x seeds through run_ocl.py: locally with N worker processes, or on SLURM (submitit).

Each (config, seed) is one run in runs/<sweep>/<config stem>/s<seed>/ (DomainBed's sweep.py):
run_ocl.py writes its resolved config, log, checkpoints, results.json and finally `done` there. A relaunch
skips every run that has `done` and resumes the others from their last checkpoint; `--clean` deletes the
incomplete ones instead. On a SLURM cluster a relaunch also skips the runs whose tasks squeue still lists
(_slurm/queued.json records what was submitted), and its arrays start after theirs. The paper reports 5
independent runs per cell (Sec. VI), hence 5 seeds by default.

    python sweep.py configs/table2/*.yaml --workers 2 --preset configs/cpu.yaml --name table2_cpu
    python sweep.py configs/table3/*.yaml --slurm --slurm-partition gpu
    python sweep.py configs/debug.yaml --seeds 2 --slurm --slurm-cluster local --slurm-gpus 0   # try it here
    python sweep.py --quick              # Table II at M = 500 + the reference rows, 3 seeds, configs/quick.yaml
    python sweep.py configs/table3/a_none.yaml --seeds 2 --first-seed 3   # seeds 3 and 4 only
"""
from __future__ import annotations

import argparse
import functools
import getpass
import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from methods import REFERENCE_ROWS, get_method
from utils.config import ConfigError, load_config
from utils.locks import FolderBusy, folder_holder, hold_folder, release_folder
from utils.io import atomic_write_json
from utils.runtime import die_with_parent, usable_cores

REPO = Path(__file__).resolve().parent
QUICK_CONFIGS = ['configs/table2/*_m500.yaml', 'configs/table2/source_only.yaml', 'configs/table2/scan_context.yaml',
                 'configs/table2/joint.yaml']
QUICK_PRESET = str(REPO / 'configs' / 'quick.yaml')  # the CPU preset, one step per 4 scans
RESERVED = ('seed', 'run_dir')  # set by the sweep for every run; an override would break the layout


class SweepError(ValueError):
    """A sweep argument is invalid; the message names the argument or file."""


@dataclass
class Job:
    run_dir: Path        # runs/<sweep>/<config stem>/s<seed>, absolute
    seed: int
    configs: list[str]   # preset files, then the cell's config file (absolute paths)
    sets: list[str]      # the user's dotted key=value overrides, applied last

    @property
    def done(self) -> bool:
        return (self.run_dir / 'done').is_file()

    def command(self, threads: int) -> list[str]:
        # num_threads comes before the user's overrides so that --set num_threads=... wins.
        return [sys.executable, str(REPO / 'run_ocl.py'), '--resume', *self.configs, f'seed={self.seed}',
                f'run_dir={self.run_dir}', 'progress=false', f'num_threads={threads}', *self.sets]

    @functools.cached_property
    def method(self) -> str:
        """The method.name this run resolves to."""
        return load_config(self.configs, [f'seed={self.seed}', *self.sets])['method']['name']

    @property
    def cost(self) -> float:
        """Relative wall time (Method.relative_cost; a training-free reference row only evaluates, as source-only)."""
        return get_method('source_only').relative_cost if self.method in REFERENCE_ROWS \
            else get_method(self.method).relative_cost

    def identity(self) -> dict:
        """What makes this run this run; stored as sweep.json and compared when a finished run is skipped."""
        return {'configs': [os.path.relpath(c, REPO) for c in self.configs], 'sets': self.sets}

    def stale(self) -> bool:
        """Finished by another sweep of the same name with other configs or overrides (an unreadable
        sweep.json, say after a full disk, cannot tell: not stale)."""
        try:
            return json.loads((self.run_dir / 'sweep.json').read_text()) != self.identity()
        except (OSError, ValueError):
            return False


def expand(patterns: list[str]) -> list[Path]:
    """Config globs -> files in sorted order; a pattern that matches nothing is an error."""
    files = []
    for pattern in patterns:
        found = sorted(glob.glob(pattern)) or sorted(glob.glob(str(REPO / pattern)))
        if not found:
            raise SweepError(f'config pattern {pattern!r} matches no file')
        files += [Path(f).resolve() for f in found if Path(f).resolve() not in files]
    stems = [f.stem for f in files]
    if len(set(stems)) != len(stems):
        raise SweepError(f'two configs share a file name (run folders are named by it): {stems}')
    return files


def plan(configs: list[Path], seeds: int, root: Path, presets: list[str], sets: list[str],
         first_seed: int = 0) -> list[Job]:
    """Every (config, seed) run of the sweep, seeds first_seed .. first_seed + seeds - 1, config-major, as jobs
    (nothing is checked or started)."""
    for item in sets:
        if item.split('=', 1)[0].strip() in RESERVED:
            raise SweepError(f'--set {item!r}: the sweep sets {" and ".join(RESERVED)} itself')
    presets = [str(Path(p).resolve()) for p in presets]
    return [Job(run_dir=(root / cfg.stem / f's{seed}').resolve(), seed=seed, configs=[*presets, str(cfg)],
                sets=list(sets)) for cfg in configs for seed in range(first_seed, first_seed + seeds)]


def check_configs(jobs: list[Job]) -> None:
    """Resolve every job's config and run its method's own checks now, as run_ocl.py does first, so a typo or a
    setting the method refuses fails the sweep (ConfigError) before anything starts."""
    for job in jobs:
        cfg = load_config(job.configs, [f'seed={job.seed}', *job.sets])
        if cfg['method']['name'] not in REFERENCE_ROWS:  # a training-free row has no method to check
            get_method(cfg['method']['name']).check_config(cfg)


# The local runs now running, and whether the sweep is stopping: an interrupt (Ctrl-C, SIGTERM) stops them
# (stop_running), and no run starts after it; the lock keeps a run from starting while they are stopped.
RUNNING: set[subprocess.Popen] = set()
STOPPING = threading.Event()
RUNNING_LOCK = threading.Lock()


def launch(job: Job, threads: int) -> int:
    """Run one job to completion in a subprocess and return its exit code (1 where it could not start: the
    error goes to stderr.txt); stderr (warnings, tracebacks) goes to <run_dir>/stderr.txt.

    stdout is discarded because run_ocl.py tees it into <run_dir>/log.txt itself. The child dies with the
    sweep (die_with_parent), so a killed sweep leaves no run going on that would hold its folder, and ignores
    SIGUSR2: SLURM sends it to every process of a task before its time limit, and it is the task's to handle
    (SlurmRun.checkpoint), not the run's, which it would kill before submitit could requeue it.
    """
    try:
        job.run_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_json(job.run_dir / 'sweep.json', job.identity())
        err = open(job.run_dir / 'stderr.txt', 'a')
    except OSError as e:  # a full disk, a read-only folder: this run fails, the sweep goes on
        print(f'sweep.py: cannot prepare {job.run_dir}: {e}', file=sys.stderr)
        return 1
    with err:
        with RUNNING_LOCK:
            if STOPPING.is_set():
                return 130
            try:
                proc = subprocess.Popen(job.command(threads), cwd=REPO, stdout=subprocess.DEVNULL, stderr=err,
                                        preexec_fn=_child_setup(os.getpid()))
            except OSError as e:
                print(f'sweep.py: cannot start the run: {e}', file=err)
                return 1
            RUNNING.add(proc)
        try:
            return proc.wait()
        finally:
            RUNNING.discard(proc)


def _child_setup(parent: int):
    """preexec_fn of a run: die with the sweep (die_with_parent) and ignore SIGUSR2 (launch)."""
    die = die_with_parent(parent)

    def preexec() -> None:
        signal.signal(signal.SIGUSR2, signal.SIG_IGN)  # kept across exec
        if die is not None:
            die()
    return preexec


def terminate_running() -> None:
    """SIGTERM to every local run, no lock and no wait: callable from a signal handler that interrupted this
    thread inside launch (its proc.wait holds the Popen's lock, a with RUNNING_LOCK block would hold that);
    no run starts after it."""
    STOPPING.set()
    for proc in list(RUNNING):
        proc.terminate()


def stop_running() -> None:
    """SIGTERM to every local run still running, then wait for them (a relaunch resumes each from its last
    checkpoint); no run starts after this."""
    with RUNNING_LOCK:
        STOPPING.set()
        for proc in list(RUNNING):
            proc.terminate()
    for proc in list(RUNNING):
        proc.wait()


def finished_method(run_dir: Path) -> str | None:
    """The method.name of a finished run (its results.json), None where unreadable."""
    try:
        return json.loads((run_dir / 'results.json').read_text()).get('method')
    except (OSError, ValueError, AttributeError):
        return None


def stages(jobs: list[Job]) -> tuple[Job | None, list[Job], list[Job]]:
    """Split the jobs (the runs still to do) so that no two concurrent runs build the same cache entry.

    On one machine the caches are locked (utils.locks), so this only saves workers from waiting on a lock;
    on SLURM, runs on different nodes may share a network file system that ignores the locks.

    The lead: one job alone (it generates the synthetic world and the BEV caches, shared by every run, and the
    offline model, shared by every seed: pretrain.seed), never a training-free row (Scan Context builds no
    model). It is a source-only run where the sweep has one: that builds the same and then only evaluates, so
    the other cores wait minutes, not a whole online run (on 2 cores the first A-GEM run kept one idle for
    20 min). The firsts: the first seed of every other cell
    (each builds what only its cell uses, such as Scan Context's descriptors). The rest: the other seeds. A
    finished run (`done`) has built what its run needs: once the sweep folder holds one (other than a
    training-free row's), there is no lead, and
    a cell with one needs no first seed of its own (a relaunch with more seeds starts them all at once). The
    firsts and the rest are each sorted longest first (Method.relative_cost: A-GEM and joint before the
    others, reference rows last). Assumes the cells share data and offline settings, as the table configs do.
    """
    cells = list(dict.fromkeys(j.run_dir.parent for j in jobs))
    built = {cell for cell in cells if any(cell.glob('*/done'))}
    # a training-free row (Scan Context) builds no offline model: it can neither lead nor stand for one built
    shared_built = any(finished_method(done.parent) not in REFERENCE_ROWS
                       for sweep_dir in {cell.parent for cell in cells} for done in sweep_dir.glob('*/*/done'))
    firsts = [next(j for j in jobs if j.run_dir.parent == cell) for cell in cells if cell not in built]
    lead = None
    trained = [j for j in firsts if j.method not in REFERENCE_ROWS]
    if trained and not shared_built:
        lead = next((j for j in trained if j.method == 'source_only'), trained[0])
    rest = [j for j in jobs if j not in firsts]
    # longest first, so that the sweep does not end on one long run beside idle workers
    by_cost = lambda part: sorted(part, key=lambda j: -j.cost)  # noqa: E731 (stable: config order otherwise)
    return lead, by_cost([j for j in firsts if j is not lead]), by_cost(rest)


def waves(jobs: list[Job]) -> list[list[Job]]:
    """stages() as waves, each started when the one before has ended (the SLURM arrays, --dry-run): the lead
    alone, then the firsts, then the rest; empty waves left out."""
    lead, firsts, rest = stages(jobs)
    return [w for w in ([lead] if lead else [], firsts, rest) if w]


def prerequisites(jobs: list[Job]) -> list[tuple[Job, list[int]]]:
    """The jobs in waves() order, each with the positions (in that order) of the jobs that must end before
    it starts: the lead before every other job, and a cell's first seed before the cell's other seeds. A
    local sweep starts each job once these have ended, rather than waiting for a whole wave: a cell's later
    seeds need not wait for another cell's first seed (on 2 cores, make quick's second wave ended on
    one run beside an idle worker)."""
    lead, firsts, rest = stages(jobs)
    order = ([lead] if lead else []) + firsts + rest
    at = {id(j): i for i, j in enumerate(order)}
    first_of = {j.run_dir.parent: at[id(j)] for j in ([lead] if lead else []) + firsts}
    out = []
    for job in order:
        after = [] if lead is None or job is lead else [at[id(lead)]]
        first = first_of.get(job.run_dir.parent)
        if first is not None and first != at[id(job)] and first not in after:
            after.append(first)
        out.append((job, after))
    return out


def local_threads(workers: int) -> int:
    """Torch threads of every local run: the cores shared by `workers` concurrent runs."""
    return max(1, usable_cores() // workers)


def time_left(took: list[tuple[float, float]], running: list[tuple[float, float]], waiting: list[float],
              workers: int) -> float | None:
    """Seconds until the sweep ends, roughly, or None before a run has taught the rate: `took` holds (cost,
    wall s) of the runs that succeeded (the lead left out), `running` (cost, s run so far), `waiting` the costs.
    Each run takes its Job.cost times the succeeded runs' seconds per unit of cost; the workers share the
    sum, but the sweep lasts at least as long as its longest run left."""
    if not took:
        return None
    per_cost = sum(s for _, s in took) / sum(c for c, _ in took)
    left = [max(0.0, c * per_cost - ran) for c, ran in running] + [c * per_cost for c in waiting]
    return max(sum(left) / workers, max(left, default=0.0))


def duration(seconds: float) -> str:
    """'42 s', '17 min', '3 h 05 min'."""
    if round(seconds) < 60:
        return f'{seconds:.0f} s'
    minutes = round(seconds / 60)
    return f'{minutes} min' if minutes < 60 else f'{minutes // 60} h {minutes % 60:02d} min'


def run_local(jobs: list[Job], workers: int) -> list[Job]:
    """Run the jobs `workers` at a time, each as soon as its prerequisites() have ended (failed or not: a
    later seed then builds what it needs itself, under the cache locks) and a worker is free, in waves()
    order among those ready; return the failed jobs.

    Every run gets cores // workers torch threads, whenever it runs: the thread count changes a run's
    numbers (the reduction order), so a run repeated alone or relaunched later gives the numbers it gave in
    the full sweep. The lead runs alone and leaves the other cores idle; its offline pre-training has its
    own thread count (pretrain.num_threads).

    Each ended run is printed with its wall time, how many have ended and, once a run other than the lead
    has succeeded, the time left (time_left, from the succeeded runs that started from scratch: the lead's
    time holds the world and the offline model, a failure's the seconds until it failed, and a run resumed
    from a checkpoint ran only its rest)."""
    threads = local_threads(workers)
    order = prerequisites(jobs)
    lead = stages(jobs)[0]  # the run the others wait for, or None
    failed: list[Job] = []
    with ThreadPoolExecutor(max_workers=workers) as pool:
        try:
            _run_all(pool, order, lead, threads, workers, failed)
        except BaseException:  # Ctrl-C, SIGTERM (main) or a crash here: the runs stop with the sweep, not after
            pool.shutdown(wait=False, cancel_futures=True)
            stop_running()
            raise
    return failed


def _run_all(pool: ThreadPoolExecutor, order: list[tuple[Job, list[int]]], lead: Job | None, threads: int,
             workers: int, failed: list[Job]) -> None:
    """run_local's loop: start each ready job on a free worker, print each ended one, append the failed."""
    waiting, ended, running = list(range(len(order))), set(), {}
    started: dict[int, float] = {}
    resumed: set[int] = set()  # runs that continue a checkpoint (a relaunched sweep's killed runs)
    took: list[tuple[float, float]] = []  # (cost, wall s) of the runs that succeeded from scratch, not the lead
    while waiting or running:
        ready = [i for i in waiting if all(k in ended for k in order[i][1])]
        for i in ready[:workers - len(running)]:
            waiting.remove(i)
            started[i] = time.time()
            if (order[i][0].run_dir / 'checkpoints' / 'last.pth').is_file():
                resumed.add(i)
            running[pool.submit(launch, order[i][0], threads)] = i
        finished, _ = wait(running, return_when=FIRST_COMPLETED)
        for future in finished:
            i = running.pop(future)
            job, code = order[i][0], future.result()
            ended.add(i)
            now = time.time()
            if code == 0 and job is not lead and i not in resumed:
                took.append((job.cost, now - started[i]))
            left = time_left(took, [(order[k][0].cost, now - started[k]) for k in running.values()],
                             [order[k][0].cost for k in waiting], workers)
            rest = f', about {duration(left)} left' if left is not None and (waiting or running) else ''
            status = 'ok' if code == 0 else f'FAILED (exit {code})'
            print(f'{status:>16}  {job.run_dir}  ({duration(now - started[i])}; {len(ended)} of {len(order)} '
                  f'ended{rest})', flush=True)
            if code != 0:
                failed.append(job)


class SlurmRun:
    """What a SLURM array task calls: launch(job, threads). At its time limit or on preemption submitit calls
    checkpoint() (it looks for the method) and requeues the task with what it returns: the same run, which
    run_ocl.py --resume continues from its last checkpoint (so a run may take several --slurm-time-min slots;
    submitit gives up after a few timeouts). Without it a run that outlived the limit was never continued."""

    def __call__(self, job: Job, threads: int) -> int:
        return launch(job, threads)

    def checkpoint(self, job: Job, threads: int):
        """Called by submitit's signal handler in the thread that is running launch: stop the run without
        waiting for it (its checkpoints are written atomically: the requeued task resumes from the last)."""
        import submitit
        terminate_running()
        return submitit.helpers.DelayedSubmission(SlurmRun(), job, threads)


QUEUED = 'queued.json'  # in the sweep's _slurm folder: run folder -> the SLURM task (array_index) submitted for it


def still_queued(folder: Path) -> dict[str, str]:
    """The runs an earlier launch submitted to SLURM that squeue still lists (pending, running, requeued):
    run folder -> task id ('<array>_<index>', or the job id of a one-run array). The caller holds `folder`
    (hold_folder), so two launches never read and rewrite QUEUED at once."""
    path = folder / QUEUED
    try:
        recorded = json.loads(path.read_text())
    except FileNotFoundError:
        return {}
    except (OSError, ValueError) as e:
        raise SweepError(f'{path}: cannot be read ({e}); remove it once squeue shows none of its tasks') from None
    advice = f'remove {path} once squeue shows none of its tasks, or every run it lists is submitted again'
    # this user's jobs, one line per array task (--array: pending tasks too, not a collapsed range), in one
    # call that succeeds whenever the controller answers; a job id reused by another user cannot match
    try:
        out = subprocess.run(['squeue', '--noheader', '--array', '--format=%i', f'--user={getpass.getuser()}'],
                             capture_output=True, text=True)
    except FileNotFoundError:
        raise SweepError(f'squeue not found: cannot tell which SLURM tasks are still queued ({advice})') from None
    if out.returncode != 0:
        raise SweepError(f'squeue failed ({out.stderr.strip() or out.returncode}): cannot tell which SLURM tasks '
                         f'are still queued ({advice})')
    listed = set(out.stdout.split())
    return {run: task for run, task in recorded.items() if task in listed}


def run_slurm(jobs: list[Job], folder: Path, args: argparse.Namespace, queued: dict | None = None) -> list[Job]:
    """Submit each wave as a SLURM job array through submitit (an optional dependency imported only here).

    Without waiting, each array starts after the previous one has ended (afterany) and nothing is reported:
    rerun the sweep later, it skips the finished runs. With args.slurm_wait (always for --slurm-cluster local
    or debug, submitit's executors that run the array on this machine), each wave is waited for before the next
    is submitted, and the failed runs are returned after their logs are named. On a cluster every submitted
    task is recorded (QUEUED) beside `queued`, the tasks of earlier launches still queued (still_queued: main
    leaves their runs out of `jobs`); the first array starts after theirs have ended.
    """
    try:
        import submitit
    except ImportError:
        raise SweepError('--slurm needs submitit: pip install submitit (see requirements-extra.txt)') from None
    cluster = args.slurm_cluster == 'slurm'
    queued = dict(queued or {})
    executor = submitit.AutoExecutor(folder=folder, cluster=args.slurm_cluster)
    wait = args.slurm_wait or not cluster
    previous, failed = ':'.join(sorted({task.split('_')[0] for task in queued.values()})), []
    for wave in waves(jobs):
        executor.update_parameters(
            timeout_min=args.slurm_time_min, cpus_per_task=args.slurm_cpus, gpus_per_node=args.slurm_gpus,
            slurm_array_parallelism=args.slurm_parallel,
            slurm_additional_parameters={'dependency': f'afterany:{previous}'} if previous else {},
            **({'slurm_partition': args.slurm_partition} if args.slurm_partition else {}))
        with executor.batch():
            submitted = [executor.submit(SlurmRun(), job, args.slurm_cpus) for job in wave]
        previous = submitted[0].job_id.split('_')[0]
        print(f'submitted {len(wave)} runs as {args.slurm_cluster} job array {previous}; logs in {folder}', flush=True)
        if cluster:
            queued.update({str(job.run_dir): sjob.job_id for job, sjob in zip(wave, submitted)})
            atomic_write_json(folder / QUEUED, queued)
        if wait:
            failed += report(wave, submitted)
            previous = ''  # the wave has ended: no dependency needed
    return failed


def report(wave: list[Job], submitted: list) -> list[Job]:
    """Wait for the submitit jobs of one wave; print each run's status, and for a failure its logs."""
    failed = []
    for job, sjob in zip(wave, submitted):
        try:
            code = sjob.result()  # launch's exit code; raises when the SLURM job itself failed (time limit, node)
            status = 'ok' if code == 0 else f'FAILED (exit {code})'
        except Exception as err:  # submitit's FailedJobError and the like: the message is in the job's log
            status = f'FAILED ({type(err).__name__})'
        print(f'{status:>16}  {job.run_dir}', flush=True)
        if status != 'ok':
            failed.append(job)
            print(f'{"":>16}  logs: {sjob.paths.stderr}, {job.run_dir / "stderr.txt"}', flush=True)
    return failed


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('configs', nargs='*', help='cell config files or globs, e.g. "configs/table2/*_m100.yaml"')
    p.add_argument('--name', help='sweep name, i.e. the folder under --root (default: the folder of the first '
                                  'config, e.g. table2; "quick" with --quick)')
    p.add_argument('--root', default='runs', help='parent of the sweep folders (default: runs)')
    p.add_argument('--seeds', type=int, help='runs per config, seeds 0..N-1 (default: 5, as in the paper)')
    p.add_argument('--first-seed', type=int, default=0, metavar='S',
                   help='start the seeds at S (seeds S..S+N-1): more seeds of a sweep finished elsewhere, '
                        'e.g. --seeds 2 --first-seed 3 for seeds 3 and 4 (default: 0)')
    p.add_argument('--preset', action='append', default=[], metavar='FILE',
                   help='config file applied before each cell config, e.g. configs/cpu.yaml (repeatable)')
    p.add_argument('--set', action='append', default=[], metavar='KEY=VALUE', dest='sets',
                   help='override applied after the configs, e.g. --set protocol=real --set '
                        'real.data_root=/data (repeatable; seed and run_dir are set by the sweep)')
    p.add_argument('--workers', type=int, help='local runs at a time; each gets cores/N torch threads '
                                               '(default: 1; 2 with --quick)')
    p.add_argument('--dry-run', action='store_true', help='list what would run (or be removed) and stop')
    p.add_argument('--clean', action='store_true', help='delete the incomplete run folders (no `done`) of this '
                                                        'sweep and stop; never while the sweep is running')
    p.add_argument('--quick', action='store_true',
                   help=f'the CPU quick mode: {" ".join(QUICK_CONFIGS)}, 3 seeds, 2 workers, '
                        '--preset configs/quick.yaml, sweep name "quick"')
    p.add_argument('--slurm', action='store_true', help='submit to SLURM through submitit instead of running here')
    p.add_argument('--slurm-partition', default='', help='SLURM partition (default: the cluster default)')
    p.add_argument('--slurm-time-min', type=int, default=240,
                   help='time limit per task in minutes (default: 240); a run that outlives it is requeued and '
                        'resumes from its last checkpoint')
    p.add_argument('--slurm-cpus', type=int, default=8, help='CPUs per run, also its torch threads (default: 8)')
    p.add_argument('--slurm-gpus', type=int, default=1, help='GPUs per run (default: 1; 0 for CPU nodes)')
    p.add_argument('--slurm-parallel', type=int, default=64, help='most runs at once in the array (default: 64)')
    p.add_argument('--slurm-wait', action='store_true',
                   help='wait for the job arrays and report the failed runs with their logs (default: submit and '
                        'return; a later relaunch skips the finished runs)')
    p.add_argument('--slurm-cluster', choices=('slurm', 'local', 'debug'), default='slurm',
                   help="submitit executor: slurm, or local / debug to try the SLURM path on this machine "
                        "(subprocesses / this process; implies --slurm-wait)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    if args.quick:
        if args.configs:
            raise SweepError('--quick chooses its own configs; drop the config arguments')
        args.configs, args.name = QUICK_CONFIGS, args.name or 'quick'
        args.seeds = 3 if args.seeds is None else args.seeds
        args.workers = 2 if args.workers is None else args.workers
        args.preset = [QUICK_PRESET, *args.preset]
    if not args.configs:
        raise SweepError('give config files (e.g. configs/table2/*.yaml) or --quick')
    seeds = 5 if args.seeds is None else args.seeds
    workers = 1 if args.workers is None else args.workers
    if seeds < 1 or workers < 1:
        raise SweepError('--seeds and --workers must be >= 1')
    if args.first_seed < 0:
        raise SweepError('--first-seed must be >= 0')
    for preset in args.preset:
        if not Path(preset).is_file():
            raise SweepError(f'--preset {preset}: file not found')

    configs = expand(args.configs)
    root = Path(args.root) / (args.name or configs[0].parent.name)
    jobs = plan(configs, seeds, root, args.preset, args.sets, args.first_seed)
    check_configs(jobs)

    if args.clean:
        incomplete = [j for j in jobs if j.run_dir.exists() and not j.done]
        busy = {j.run_dir: h for j in incomplete if (h := folder_holder(j.run_dir))}
        for run_dir, holder in busy.items():  # a running run's folder is not incomplete, it is in progress
            print(f'kept       {run_dir} (in use by {holder})')
        incomplete = [j for j in incomplete if j.run_dir not in busy]
        removed = 0
        for job in incomplete:
            if not args.dry_run:
                try:  # held while it is removed: a run that started since the check above keeps its folder
                    hold_folder(job.run_dir, 'sweep.py --clean')
                except FolderBusy as e:
                    print(f'kept       {job.run_dir} ({e})')
                    continue
                shutil.rmtree(job.run_dir)
                release_folder(job.run_dir)
            removed += 1
            print(f'{"would remove" if args.dry_run else "removed"}  {job.run_dir}')
        print(f'{removed} incomplete runs')
        return 0

    finished = [j for j in jobs if j.done]
    for job in (j for j in finished if j.stale()):
        print(f'warning: {job.run_dir} finished with other configs/overrides (see its sweep.json); '
              'it is kept and skipped, use another --name for a different sweep', file=sys.stderr)
    todo = [j for j in jobs if not j.done]
    queued = {}
    if args.slurm and args.slurm_cluster == 'slurm':  # on a cluster: runs an earlier launch left queued
        try:
            hold_folder(root / '_slurm', 'sweep.py --slurm')  # one launch at a time reads and writes QUEUED
        except FolderBusy as e:
            raise SweepError(f'another sweep is submitting this one: {e}') from None
        queued = still_queued(root / '_slurm')  # every still-listed task: runs of other configs stay recorded
    waiting = [j for j in todo if str(j.run_dir) in queued]
    for job in waiting:
        print(f'{"queued":>16}  {job.run_dir} (SLURM task {queued[str(job.run_dir)]}, submitted before)')
    todo = [j for j in todo if str(j.run_dir) not in queued]
    skipped = f', {len(waiting)} queued on SLURM (skipped)' if waiting else ''
    print(f'sweep {root}: {len(jobs)} runs, {len(finished)} finished (skipped){skipped}, {len(todo)} to run')
    if args.dry_run or not todo:
        threads = args.slurm_cpus if args.slurm else local_threads(workers)  # what the runs would get
        for k, wave in enumerate(waves(todo), 1):
            print(f'wave {k}:\n' + '\n'.join('  ' + ' '.join(job.command(threads)[1:]) for job in wave))
        return 0
    failed = run_slurm(todo, root / '_slurm', args, queued) if args.slurm else run_local(todo, workers)
    if failed:
        print(f'{len(failed)} runs failed; see stderr.txt and log.txt in their folders', file=sys.stderr)
    return 1 if failed else 0


def _interrupted(signum, frame):
    raise KeyboardInterrupt  # SIGTERM (a supervisor, `kill`) stops the runs like Ctrl-C


if __name__ == '__main__':
    signal.signal(signal.SIGTERM, _interrupted)
    try:
        sys.exit(main())
    except (SweepError, ConfigError) as e:
        sys.exit(f'error: {e}')
    except KeyboardInterrupt:
        print('interrupted: the local runs were stopped (a relaunch resumes them); SLURM arrays already '
              'submitted go on', file=sys.stderr)
        sys.exit(130)
