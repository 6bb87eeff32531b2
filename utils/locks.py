"""Locks: concurrent runs that need the same build-on-first-use cache entry build it once, and a run folder
has one writer at a time."""
from __future__ import annotations

import fcntl
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator


def _flock(f, path: Path, flags: int) -> None:
    """fcntl.flock, BlockingIOError (held elsewhere) passed on; any other failure (ENOSYS, ENOLCK: a network
    file system mounted without locks, e.g. Lustre without -o flock) as an OSError naming the file."""
    try:
        fcntl.flock(f, flags)
    except BlockingIOError:
        raise
    except OSError as e:
        raise OSError(e.errno, f'cannot lock {path}: {e.strerror} (a file system without flock? put cache_dir '
                               'and the run folders on one that has it)') from None


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock (fcntl.flock) on the file `path` for the with-block.

    Locks hold between processes of one machine (and between threads that open the file separately); network
    file systems may not honour them across nodes, which is why sweep.py still starts runs in waves.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'a') as f:
        _flock(f, path, fcntl.LOCK_EX)  # released when f is closed
        yield


def build_once(lock: Path, is_built: Callable[[], bool], build: Callable[[], None]) -> None:
    """Build a cache entry unless it exists; a concurrent caller waits on `lock`, then finds it built."""
    if is_built():
        return
    with file_lock(lock):
        if not is_built():  # built by another run while we waited
            build()


class FolderBusy(ValueError):
    """Another process holds the run folder; the message names it."""


_held: dict[Path, object] = {}  # folder -> its open lock file: a lock lasts as long as its file stays open


def hold_folder(folder: Path, script: str) -> None:
    """Lock <folder>/.lock for the rest of this process, or raise FolderBusy naming the process that holds it.

    Two scripts writing one folder would mix their results, configs and logs; the lock file records the
    holder's pid and script, and the kernel releases the lock when the holder exits, however it exits.
    """
    folder = Path(folder)
    if folder.resolve() in _held:  # this process holds it already (a second start_run in one interpreter)
        return
    for attempt in range(20):  # folder_holder takes the lock for an instant to ask: not a holder, so retry
        folder.mkdir(parents=True, exist_ok=True)
        f = open(folder / '.lock', 'a+')
        try:
            _flock(f, folder / '.lock', fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if attempt == 19:
                f.seek(0)
                holder = f.read().strip() or 'another process'
                f.close()
                raise FolderBusy(f'{folder} is in use by {holder}; wait for it to end or use another folder')
            f.close()
            time.sleep(0.05)
            continue
        try:  # the folder may have been removed while we waited (sweep.py --clean): then lock the new one
            if os.path.samestat(os.fstat(f.fileno()), os.stat(folder / '.lock')):
                break
        except FileNotFoundError:
            pass
        f.close()
    else:
        raise FolderBusy(f'{folder}: removed and made again while this process waited for it; start it again')
    f.truncate(0)
    f.write(f'pid {os.getpid()} ({script})\n')
    f.flush()
    _held[folder.resolve()] = f


def release_folder(folder: Path) -> None:
    """Let go of a folder this process holds (hold_folder), e.g. once sweep.py --clean has removed it."""
    f = _held.pop(Path(folder).resolve(), None)
    if f is not None:
        f.close()


def folder_holder(folder: Path) -> str | None:
    """Who holds <folder>/.lock ('pid N (script)'), or None when nobody does (the folder may be changed)."""
    path = Path(folder) / '.lock'
    if not path.is_file() or Path(folder).resolve() in _held:
        return None
    with open(path, 'a+') as f:
        try:
            _flock(f, path, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            return f.read().strip() or 'another process'
        fcntl.flock(f, fcntl.LOCK_UN)
    return None
