"""What the three entry scripts share: run folder + log, thread limits, device, one-line failures."""
from __future__ import annotations

import ctypes
import os
import platform
import signal
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np
import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS now, so that set_threads caps it as well)
import torch
from threadpoolctl import threadpool_limits

from utils.config import save_config
from utils.io import git_revision, remove_stale_temps
from utils.locks import hold_folder


class Tee:
    """Mirror stdout into <run_dir>/log.txt (appending, so a resumed run keeps its history). stderr (progress
    bars, warnings, the one-line error of a failed run) stays on the terminal only."""

    def __init__(self, path: Path, stream):
        self.file, self.stream = open(path, 'a', buffering=1), stream

    def write(self, text: str) -> int:
        self.file.write(text)
        return self.stream.write(text)

    def flush(self) -> None:
        self.file.flush()
        self.stream.flush()

    def isatty(self) -> bool:
        return self.stream.isatty()


def die_with_parent(parent: int) -> Callable[[], None] | None:
    """preexec_fn for a child that must not outlive this process, even when it is SIGKILLed: Linux sends the
    child SIGTERM when its parent dies (PR_SET_PDEATHSIG; strictly, when the thread that started it ends), so
    an orphaned train_offline.py or run_ocl.py never runs on beside a restarted one. None elsewhere.

    prctl is looked up here, in the parent: a dlopen between fork and exec of a process with running threads
    (torch's pool) can deadlock the child."""
    if not sys.platform.startswith('linux'):
        return None
    prctl = ctypes.CDLL(None, use_errno=True).prctl

    def preexec() -> None:
        prctl(1, signal.SIGTERM)  # 1 = PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before prctl took effect
            os._exit(1)
    return preexec


def usable_cores() -> int:
    """The cores this process may run on: its CPU affinity (a SLURM allocation, taskset, a container's cpuset),
    not os.cpu_count(), which counts the whole machine (a 128-core node for an 8-CPU job)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def set_threads(n: int) -> None:
    """n > 0: torch and the BLAS libraries of numpy and scipy all use n threads (0: each library's default).

    numpy and scipy each ship their own OpenBLAS, and neither follows torch.set_num_threads: uncapped, a sweep
    worker given one core still ran 2-thread BLAS calls beside the other worker. threadpoolctl caps the
    libraries loaded so far; this module imports both.
    """
    if n > 0:
        torch.set_num_threads(n)
        threadpool_limits(n, user_api='blas')


def stream_blas_limits() -> threadpool_limits:
    """Context for the online stream of run_ocl.py: numpy and scipy BLAS on one thread.

    Their calls there (mining, the forgetting pass's PCA) are small and come between torch's, and idle
    OpenBLAS workers busy-wait on the cores torch needs. Measured on 2 cores at the CPU preset, M = 500: an
    OCLPlace train step 402 -> 305 ms, insertion + mining 15 -> 6 ms, a forgetting pass 70 -> 19 ms.
    Evaluation keeps num_threads BLAS threads (all cores when 0): its large descriptor products run 1.9x
    faster on 2 threads than on 1.
    """
    return threadpool_limits(1, user_api='blas')


def start_run(cfg: dict, script: str, run_dir: str | Path | None = None, finished: str | None = None) -> Path | None:
    """Create and lock the run folder (default cfg['run_dir']; FolderBusy when another process holds it), remove
    what a killed run left half-written, tee the log, save the resolved config and print what runs where.

    finished: a file that marks the run done (run_ocl.py's `done`). Found once the folder is held (another
    process finished the run while this one waited for the folder), nothing is written and None returned."""
    run_dir = Path(run_dir or cfg['run_dir'])
    hold_folder(run_dir, script)
    if finished is not None and (run_dir / finished).is_file():
        print(f'{run_dir} was finished by another process meanwhile; left as it is')
        return None
    stale = remove_stale_temps(run_dir) + remove_stale_temps(run_dir / 'checkpoints')
    sys.stdout = Tee(run_dir / 'log.txt', sys.stdout)
    save_config(cfg, run_dir / 'config.yaml')
    set_threads(cfg['num_threads'])
    print(f'[{time.strftime("%Y-%m-%d %H:%M:%S")}] {script} git={git_revision()} python={platform.python_version()}'
          f' torch={torch.__version__} numpy={np.__version__} simd={torch.backends.cpu.get_cpu_capability()}'
          f' threads={torch.get_num_threads()} run_dir={run_dir}')
    if stale:
        print(f'removed {len(stale)} temporary file(s) of a killed run: {", ".join(p.name for p in stale)}')
    return run_dir


def machine() -> dict:
    """What the numbers depend on beyond the code and the config: the CPU, its cores and the SIMD kernels that
    numpy and torch chose on it (AVX-512 and AVX2 kernels differ in the last bits, and training grows such
    differences: DESIGN.md, Errors, determinism, files), and the GPU when there is one."""
    cpu = platform.processor() or platform.machine()
    try:
        with open('/proc/cpuinfo') as f:
            cpu = next(line.split(':', 1)[1].strip() for line in f if line.startswith('model name'))
    except (OSError, StopIteration):
        pass
    try:  # numpy's own record of its run-time dispatch (what np.show_runtime prints)
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
        numpy_simd = [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
    except ImportError:
        numpy_simd = []
    return {'cpu': cpu, 'cores': os.cpu_count(), 'numpy_simd': numpy_simd,
            'torch_cpu': torch.backends.cpu.get_cpu_capability(),
            'gpu': torch.cuda.get_device_name() if torch.cuda.is_available() else None}


def resolve_device(cfg: dict) -> torch.device:
    if cfg['device'] == 'cuda' and not torch.cuda.is_available():
        raise SystemExit('error: device=cuda but CUDA is not available (use device=auto or device=cpu)')
    return torch.device('cuda' if cfg['device'] != 'cpu' and torch.cuda.is_available() else 'cpu')



def script_main(main: Callable[[], None]) -> None:
    """Run a script's main. A known error (a bad config, data set or checkpoint: ValueError) and a failed
    write (OSError, e.g. a full disk) end with one line `error: ...` and exit code 1, Ctrl-C with one line
    and 130 (128 + SIGINT, as a shell reports it). Files are written atomically, so nothing half-written
    stays; --resume continues from the last checkpoint. OCLPLACE_DEBUG=1 in the environment shows the full
    traceback instead (a ValueError can also be a bug, whose one line would hide where it came from)."""
    try:
        main()
    except KeyboardInterrupt:
        print('interrupted (Ctrl-C)', file=sys.stderr)
        sys.exit(130)
    except (ValueError, OSError) as e:
        if os.environ.get('OCLPLACE_DEBUG'):
            raise
        sys.exit(f'error: {e}')
