"""Atomic file writes (temporary file + rename) and run bookkeeping, so a crash never leaves half a file."""
from __future__ import annotations

import functools
import json
import os
import pickle
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]


def _umask() -> int:
    """The process umask, read from /proc where it can be (setting it to read it would briefly give every file
    another thread creates meanwhile mode 0666)."""
    try:
        for line in Path('/proc/self/status').read_text().splitlines():
            if line.startswith('Umask:'):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)  # elsewhere, reading the umask means setting it
    os.umask(mask)
    return mask


def _atomic(path: Path, write) -> None:
    path = Path(path)
    if path.exists() and not path.is_file():  # the rename would put a file in place of a device, pipe or folder
        raise ValueError(f'{path}: not a regular file (a device, pipe or folder); give a file name')
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer's pid in the name tells remove_stale_temps whether the temporary file may still be in use
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f'.{path.name}.{os.getpid()}.', suffix='.tmp')
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; results are readable like any file the user writes
        with os.fdopen(fd, 'wb') as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(e, OSError) and e.filename is None:  # a full disk says which file (cache or run folder)
            e.filename = str(path)
        raise


def fsync_folder(folder: Path) -> None:
    """Make the renames in a folder durable (POSIX: a rename reaches the disk with its folder's entry)."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def remove_stale_temps(folder: Path) -> list[Path]:
    """Delete the temporary files that a killed writer left in folder (a checkpoint's can be hundreds of MB).
    A file whose writer (the pid in its name, `_atomic`) is still alive is kept: eval.py, for one, writes its
    JSON next to a run's checkpoints without the run's lock. Names without a pid are from older writers."""
    stale = sorted(p for p in Path(folder).glob('.*.tmp') if not _writer_alive(p))
    for path in stale:
        path.unlink(missing_ok=True)
    return stale


def _writer_alive(tmp: Path) -> bool:
    """Whether the process that named this temporary file (.<name>.<pid>.<random>.tmp) still runs."""
    parts = tmp.name.rsplit('.', 3)  # [..name, pid, random, 'tmp']
    if len(parts) < 4 or not parts[1].isdigit():
        return False
    pid = int(parts[1])
    if pid == os.getpid():
        return False  # this process is not writing it now: it asked to clean up
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        pass
    return True


def check_out_file(path: Path | str, flag: str = '--out') -> Path:
    """The output file `path` if it can be written there; ValueError naming `flag` if a folder stands at the
    path or a file stands where one of its folders would be (found before the work, not after it)."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f'{flag} {path}: is a folder; give a file name')
    if path.exists() and not path.is_file():  # /dev/stdout: the atomic rename would replace it, not write to it
        raise ValueError(f'{flag} {path}: not a regular file (a device or pipe); give a file name')
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ValueError(f'{flag} {path}: {parent} is a file, not a folder')
            break
    return path


def atomic_write_text(path: Path, text: str) -> None:
    _atomic(path, lambda f: f.write(text.encode()))


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + '\n')


def atomic_save_npy(path: Path, array: np.ndarray) -> None:
    _atomic(path, lambda f: np.save(f, array))


def _to_torch(obj: Any) -> Any:
    # torch.load(weights_only=True) refuses numpy arrays, so checkpoints hold tensors instead.
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.array(obj))  # a copy: memory views may be read-only
    if isinstance(obj, dict):
        return {k: _to_torch(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_torch(v) for v in obj)
    return obj


def atomic_torch_save(path: Path, obj: Any) -> None:
    _atomic(path, lambda f: torch.save(_to_torch(obj), f))


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or not what the caller needs; the message names the file."""


def torch_load(path: Path) -> Any:
    """torch.load on the CPU with weights_only; a missing, truncated or foreign file is a CheckpointError."""
    try:
        return torch.load(path, map_location='cpu', weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f'{path}: checkpoint not found') from None
    except pickle.UnpicklingError:  # torch's own message advises weights_only=False: unsafe, and not the fix
        raise CheckpointError(f'{path}: cannot be read: not a checkpoint of tensors and plain data '
                              '(torch.load, weights_only=True)') from None
    except (OSError, RuntimeError, EOFError, ValueError, IndexError, KeyError) as e:  # what torch's parser meets
        # in a truncated, damaged (a flipped bit: UnicodeDecodeError, ValueError, IndexError) or foreign file
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f'{path}: cannot be read (truncated, damaged, or not a torch file): {first}') from None


def load_checkpoint(path: Path, keys: tuple[str, ...]) -> dict:
    """torch_load of one of this repository's checkpoints: a dict holding at least `keys`."""
    ckpt = torch_load(path)
    missing = [k for k in keys if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise CheckpointError(f'{path}: not a checkpoint of the expected kind (missing {", ".join(missing)})')
    return ckpt


@functools.cache  # once per process: the code that runs was read at its start, later edits do not change it
def git_revision() -> str:
    """Commit of the code that runs, with '-dirty' when the work tree has changes; 'unknown' outside git."""
    try:
        rev = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=REPO, capture_output=True,
                             text=True, check=True).stdout.strip()
        dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'], cwd=REPO,
                               capture_output=True, text=True).stdout.strip()
        return rev + ('-dirty' if dirty else '')
    except (OSError, subprocess.CalledProcessError):
        return 'unknown'
