"""Cache locks: concurrent runs that need the same build-on-first-use cache entry build it once."""
from __future__ import annotations

import fcntl
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator


@contextmanager
def file_lock(path: Path) -> Iterator[None]:
    """Hold an exclusive advisory lock (fcntl.flock) on the file `path` for the with-block.

    The pattern: a run that finds an entry missing takes the lock, checks again and builds; a concurrent run
    waits, then finds it built. Locks hold between processes of one machine (and between threads that open the
    file separately); network file systems may not honour them across nodes, which is why sweep.py still
    starts runs in waves.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'a') as f:
        fcntl.flock(f, fcntl.LOCK_EX)  # released when f is closed
        yield
