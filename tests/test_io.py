"""Run bookkeeping in utils/: atomic writes (file modes), checkpoint loading errors."""
import os
import stat

import pytest
import torch

from utils.io import CheckpointError, atomic_torch_save, atomic_write_json, atomic_write_text, torch_load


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


def test_torch_load_names_a_missing_or_broken_file(tmp_path):
    with pytest.raises(CheckpointError, match=r'nope\.pth: checkpoint not found'):
        torch_load(tmp_path / 'nope.pth')
    (tmp_path / 'junk.pth').write_bytes(b'not a checkpoint')
    with pytest.raises(CheckpointError, match=r'junk\.pth: cannot be read'):
        torch_load(tmp_path / 'junk.pth')
    with pytest.raises(CheckpointError, match=r'cannot be read'):
        torch_load(tmp_path)  # a folder
