"""Run bookkeeping in utils/: atomic writes (file modes), checkpoint loading errors."""
import os
import stat

import pytest
import torch

from utils.io import (CheckpointError, atomic_torch_save, atomic_write_json, atomic_write_text, check_out_file,
                      torch_load)


@pytest.mark.parametrize('umask, mode', [(0o022, 0o644), (0o077, 0o600)])
def test_atomic_writes_respect_the_umask(tmp_path, umask, mode):
    old = os.umask(umask)
    try:
        atomic_write_text(tmp_path / 'config.yaml', 'a: 1\n')
        atomic_write_json(tmp_path / 'results.json', {'a': 1})
        atomic_torch_save(tmp_path / 'last.pth', {'a': torch.zeros(1)})
    finally:
        os.umask(old)
    assert {p.name: stat.S_IMODE(p.stat().st_mode) for p in tmp_path.iterdir()} == \
        {'config.yaml': mode, 'results.json': mode, 'last.pth': mode}


@pytest.mark.filterwarnings('ignore:Detected pickle protocol')  # torch's, for a flipped protocol byte
def test_torch_load_names_a_missing_or_broken_file(tmp_path):
    with pytest.raises(CheckpointError, match=r'nope\.pth: checkpoint not found'):
        torch_load(tmp_path / 'nope.pth')
    (tmp_path / 'junk.pth').write_bytes(b'not a checkpoint')
    with pytest.raises(CheckpointError, match=r'junk\.pth: cannot be read'):
        torch_load(tmp_path / 'junk.pth')
    with pytest.raises(CheckpointError, match=r'cannot be read'):
        torch_load(tmp_path)  # a folder
    (tmp_path / 'random.pth').write_bytes(bytes(range(256)) * 8)  # unpickles into nonsense, not into tensors
    with pytest.raises(CheckpointError, match=r'random\.pth: cannot be read: not a checkpoint of tensors') as e:
        torch_load(tmp_path / 'random.pth')
    assert 'weights_only=False' not in str(e.value)  # torch's advice: unsafe, and no fix for a foreign file
    atomic_torch_save(tmp_path / 'ok.pth', {'w': torch.arange(50.0), 'progress': {'env': 1}})
    good = (tmp_path / 'ok.pth').read_bytes()
    for i in range(len(good)):  # a flipped bit (a bad disk) loads or is a CheckpointError, never a traceback
        flipped = bytearray(good)
        flipped[i] ^= 0x10
        (tmp_path / 'flip.pth').write_bytes(bytes(flipped))
        try:
            torch_load(tmp_path / 'flip.pth')
        except CheckpointError as e:
            assert str(e).startswith(f'{tmp_path / "flip.pth"}: cannot be read')


def test_an_output_path_that_cannot_be_a_file_is_named_before_the_work(tmp_path):
    (tmp_path / 'a.pth').write_bytes(b'x')
    (tmp_path / 'folder').mkdir()
    assert check_out_file(tmp_path / 'new' / 'deeper' / 'r.json') == tmp_path / 'new' / 'deeper' / 'r.json'
    with pytest.raises(ValueError, match=r'--out .*a\.pth/x\.json: .*a\.pth is a file, not a folder'):
        check_out_file(tmp_path / 'a.pth' / 'x.json')
    with pytest.raises(ValueError, match=r'--stats-out .*folder: is a folder; give a file name'):
        check_out_file(tmp_path / 'folder', '--stats-out')
    assert sorted(p.name for p in tmp_path.iterdir()) == ['a.pth', 'folder']  # nothing created


def test_a_full_disk_names_the_file_and_leaves_no_temporary_file(tmp_path, monkeypatch):
    import errno
    import utils.io

    def full(*args, **kw):
        raise OSError(errno.ENOSPC, 'No space left on device')
    monkeypatch.setattr(utils.io.os, 'fsync', full)
    with pytest.raises(OSError, match=rf"No space left on device: '{tmp_path / 'ckpt.pth'}'"):
        atomic_torch_save(tmp_path / 'ckpt.pth', {'x': torch.zeros(3)})
    assert list(tmp_path.iterdir()) == []


def test_a_folder_probed_by_folder_holder_is_still_taken(tmp_path):
    """folder_holder takes the lock for an instant to ask who holds it; hold_folder meanwhile waits, not fails."""
    import fcntl
    import threading
    from utils.locks import hold_folder
    (tmp_path / 'run').mkdir()
    probe = open(tmp_path / 'run' / '.lock', 'a+')
    fcntl.flock(probe, fcntl.LOCK_EX)
    threading.Timer(0.2, probe.close).start()  # a probe that lets go after 0.2 s
    hold_folder(tmp_path / 'run', 'test')
    assert (tmp_path / 'run' / '.lock').read_text().startswith(f'pid {os.getpid()} (test)')


def test_a_device_or_pipe_is_never_replaced_by_an_atomic_write(tmp_path):
    # The write goes to a temporary file renamed over the path: over /dev/null (or a terminal) as root that
    # would put a regular file in place of the device.
    pipe = tmp_path / 'pipe'
    os.mkfifo(pipe)
    with pytest.raises(ValueError, match=r'--out .*pipe: not a regular file'):
        check_out_file(pipe)
    with pytest.raises(ValueError, match=r'pipe: not a regular file \(a device, pipe or folder\)'):
        atomic_write_text(pipe, 'x')
    assert stat.S_ISFIFO(os.stat(pipe).st_mode)  # (a real device is not risked here: a regression would replace it)


def test_a_folder_removed_while_a_run_waits_for_it_is_taken_anew(tmp_path):
    """sweep.py --clean holds a folder while it removes it; a run waiting for the lock then locks the new
    folder's lock file, not the removed one's (it would write into a folder that no longer exists)."""
    import fcntl
    import shutil
    import threading
    from utils.locks import _held, hold_folder
    run = tmp_path / 'run'
    run.mkdir()
    cleaner = open(run / '.lock', 'a+')
    fcntl.flock(cleaner, fcntl.LOCK_EX)

    def clean():
        shutil.rmtree(run)
        cleaner.close()
    threading.Timer(0.2, clean).start()
    hold_folder(run, 'late')
    assert run.is_dir() and (run / '.lock').read_text().startswith(f'pid {os.getpid()} (late)')
    assert os.path.samestat(os.fstat(_held[run.resolve()].fileno()), os.stat(run / '.lock'))


def test_a_file_system_without_locks_is_one_error_naming_the_lock_file(tmp_path, monkeypatch):
    """Lustre mounted without -o flock answers flock with ENOSYS: an error naming the file and what to do,
    not a bare '[Errno 38] Function not implemented'."""
    import errno
    import fcntl
    from utils import locks

    def no_flock(f, flags):
        raise OSError(errno.ENOSYS, 'Function not implemented')
    monkeypatch.setattr(fcntl, 'flock', no_flock)
    with pytest.raises(OSError, match=r'cannot lock .*x\.lock: Function not implemented \(a file system without '
                                      r'flock\?') as e:
        with locks.file_lock(tmp_path / 'x.lock'):
            pass
    assert e.value.errno == errno.ENOSYS
    with pytest.raises(OSError, match=r'cannot lock .*run/\.lock'):
        locks.hold_folder(tmp_path / 'run', 'test')
