"""Which sequence is streamed and which are evaluated (datasets.protocol.load_environments): each Environment's
`train` is the configured training sequence and its `tests` the configured test sequences, in order.

The synthetic protocol's config names no sequences (the world generator numbers them), so this is checked on
the real protocol: KITTI sequences in the native layout, written with tests/test_real_protocol.py's scene
and writer. Each sequence gets its own number of scans, so a sequence read under the wrong role shows in its
length as well as in its name.
"""
from pathlib import Path

import numpy as np
import pytest

from datasets.protocol import load_environments
from tests.test_real_protocol import SCAN_DT_S, scene, sensor_scans, trajectory, write_kitti, yaw_poses
from utils.config import load_config

SCANS = {'00': 6, '02': 8, '08': 10}  # configs/default.yaml real.environments.kitti: train '00', test ['02', '08']


@pytest.fixture(scope='module')
def data_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp('data')
    world = scene(np.random.default_rng(0), aerial=False)
    for s, (seq, n) in enumerate(SCANS.items()):
        xyz, yaw = trajectory(np.arange(n) * SCAN_DT_S, 1.8)
        poses = yaw_poses(xyz, yaw)
        write_kitti(root / 'kitti', seq, sensor_scans(world, poses, 300, np.random.default_rng(s)), poses,
                    np.arange(n) * SCAN_DT_S, 0.0)
    return root


def kitti_environment(data_root: Path, cache: Path, *overrides: str):
    # every scan kept (the loops' scans are ~8 m apart, but no 1 m subsampling should decide the lengths)
    cfg = load_config(['configs/debug.yaml'], ['protocol=real', f'real.data_root={data_root}', 'real.order=[kitti]',
                                               f'cache_dir={cache}', 'real.environments.kitti.subsample_m=0.0',
                                               *overrides])
    envs = load_environments(cfg)
    assert [e.name for e in envs] == ['kitti']
    return envs[0]


def test_default_kitti_streams_00_and_evaluates_02_then_08(data_root, tmp_path):
    env = kitti_environment(data_root, tmp_path / 'cache')
    assert (env.train.name, len(env.train)) == ('kitti/00', 6)
    assert [(s.name, len(s)) for s in env.tests] == [('kitti/02', 8), ('kitti/08', 10)]


def test_roles_follow_the_config_not_the_folder_order(data_root, tmp_path):
    # the training sequence last on disk and the tests in reverse order: the roles and order come from the config
    env = kitti_environment(data_root, tmp_path / 'cache', "real.environments.kitti.train='08'",
                            "real.environments.kitti.test=['02', '00']")
    assert (env.train.name, len(env.train)) == ('kitti/08', 10)
    assert [(s.name, len(s)) for s in env.tests] == [('kitti/02', 8), ('kitti/00', 6)]
