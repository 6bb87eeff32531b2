"""Cache locks: concurrent runs that need the same build-on-first-use cache entry build it once."""
from __future__ import annotations

import fcntl
from contextlib import contextmanager
from pathlib import Path
from typing import Callable, Iterator


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock (fcntl.flock) on the file `path` for the with-block.

    Locks hold between processes of one machine (and between threads that open the file separately); network
    file systems may not honour them across nodes, which is why sweep.py still starts runs in waves.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'a') as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # released when f is closed
        yield


def build_once(lock: Path, is_built: Callable[[], bool], build: Callable[[], None]) -> None:
    """Build a cache entry unless it exists; a concurrent caller waits on `lock`, then finds it built."""
    if is_built():
        return
    with file_lock(lock):
        if not is_built():  # built by another run while we waited
            build()
