"""The environments of a run, in protocol order, each as BEV sequences (train stream + test sequences).

`load_environments(cfg)` reads `cfg['protocol']` ('synthetic' or 'real'): the synthetic world is generated
into the cache on first use and read back through the KITTI loader, exactly like real KITTI; the real
datasets are read by their native-format loaders. Either way every sequence goes through the BEV cache.
`load_scan_contexts(cfg)` gives the test sequences as Scan Context descriptors instead, on the BEV cache's frames.
`open_trajectories(cfg, names)` gives only their poses and times (the synthetic world is not generated for it).
"""
from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from pathlib import Path

from datasets.base import DatasetError, LidarSequence
from datasets.cache import MAX_SKIP_SHARE, BevSequence, ScanContextSequence, load_or_build, load_or_build_scan_context
from utils.config import config_hash


@dataclass
class Environment:
    name: str
    train: BevSequence | None  # None where only the tests are read (load_scan_contexts)
    tests: list[BevSequence] | list[ScanContextSequence]
    eval: dict  # revisit_radius_m, fp_radius_m (None = revisit radius), exclusion_s, min_support


# real.environments.*.loader -> (module, class); the modules import their optional packages only when used
LOADERS = {'kitti': ('datasets.kitti', 'KittiSequence'), 'nclt': ('datasets.nclt', 'NcltSequence'),
           'helipr': ('datasets.helipr', 'HeliprSequence'), 'botanic': ('datasets.botanic', 'BotanicSequence'),
           'wildplaces': ('datasets.wildplaces', 'WildPlacesSequence'), 'mars': ('datasets.mars', 'MarsSequence')}


def loader_class(loader: str) -> type:
    if loader not in LOADERS:
        raise DatasetError(f'unknown loader {loader!r}')
    module, name = LOADERS[loader]
    return getattr(importlib.import_module(module), name)


def loader_versions(cfg: dict, names: list[str]) -> dict[str, int]:
    """Each real environment's loader version (the keys of what its raw data made hold it)."""
    envs = cfg['real']['environments']
    return {n: loader_class(envs[n]['loader']).version for n in names}


def _open_real(loader: str, root: Path, seq: str, env_cfg: dict) -> LidarSequence:
    if loader == 'mars':
        return loader_class(loader)(root, seq, ground_truth=env_cfg['ground_truth'],
                                    time_offset_s=env_cfg['time_offset_s'], lidar_in_body=env_cfg['mount'],
                                    blind_m=env_cfg['blind_m'])
    return loader_class(loader)(root, seq)


def bev_settings(cfg: dict, env_cfg: dict) -> dict:
    g = cfg['bev']
    return {'kind': env_cfg['bev'], 'range_m': g['range_m'],
            'z_range_m': env_cfg['z_range_m'] if env_cfg['z_range_m'] is not None else g['range_m'],
            'voxel_m': g['voxel_m'], 'pixel_m': g['pixel_m'], 'density_cap': g['density_cap'],
            'height_clip_m': g['height_clip_m'], 'aggregate': env_cfg['aggregate'],
            'subsample_m': env_cfg.get('subsample_m', 0.0)}


def environment_names(cfg: dict) -> list[str]:
    return list(cfg[cfg['protocol']]['order'])


def synthetic_source(cfg: dict) -> dict:
    """What identifies the synthetic world's raw scans in cache keys (BEV and Scan Context entries, the offline
    model): its settings and the generator version, since a new generator rewrites the world in place under
    the same settings folder."""
    from datasets.synthetic.world import GENERATOR_VERSION
    world = {k: v for k, v in cfg['synthetic']['world'].items() if k != 'workers'}
    return {'loader': 'synthetic', 'world': world, 'generator': GENERATOR_VERSION}


def data_record(cfg: dict, names: list[str]) -> dict:
    """What the raw data of environments `names` are, beyond the config: the synthetic world's settings and
    generator version, or the data root and each real loader's version (a later commit may change either
    under the same config; checkpoints keep this to refuse a resume across such a change). The data root is
    made absolute (os.path.abspath: a relative one names other files from another working directory; an
    absolute one keeps its words, links unresolved, so its offline model's key is what it was)."""
    if cfg['protocol'] == 'synthetic':
        return synthetic_source(cfg)
    return comparable_data({'root': cfg[cfg['protocol']]['data_root'], 'loaders': loader_versions(cfg, names)})


def comparable_data(record: dict) -> dict:
    """A data record with its root made absolute as data_record makes it: a checkpoint written before the root
    was (a relative root, as typed) then compares as it did, read from the working directory it resumes in."""
    root = record.get('root')
    return {**record, 'root': os.path.abspath(root)} if isinstance(root, str) and root else record


def offline_model_settings(cfg: dict) -> dict:
    """What an offline model's weights depend on besides the thread count: the environments it is trained on
    (the first, or every one for pretrain.environments 'all') with their blocks and raw data, the BEV images,
    the network, the pre-training settings and the numerics. The shared offline model's cache key
    (run_ocl.py, with the thread count added) and train_offline.py's --resume check read it; the online
    settings (method, memories, seed) are not in it: the runs of one setting share one offline model."""
    from utils.runtime import resolve_device
    block, names = cfg[cfg['protocol']], environment_names(cfg)
    trained = names if cfg['pretrain']['environments'] == 'all' else names[:1]
    return {'protocol': cfg['protocol'], 'envs': trained, 'env_cfg': {n: block['environments'][n] for n in trained},
            'data': data_record(cfg, trained),
            'bev': cfg['bev'], 'model': cfg['model'],
            'pretrain': {k: v for k, v in cfg['pretrain'].items() if k not in ('checkpoint', 'run_dir', 'num_threads')},
            'numerics': {'channels_last': cfg['channels_last'], 'precision': cfg['precision'],
                         'device': resolve_device(cfg).type}}


def real_roots(cfg: dict, names: list[str]) -> dict[str, Path]:
    """Each real environment's dataset folder (real.data_root / its path), DatasetError naming the first that is
    unset or missing: cheap, so the scripts check it before they create a run folder."""
    block = cfg['real']
    if not block['data_root']:
        raise DatasetError('real.data_root is empty: set it to the folder holding the datasets '
                           '(e.g. real.data_root=/data)')
    roots = {n: Path(block['data_root']) / block['environments'][n]['path'] for n in names}
    for n, root in roots.items():
        if not root.is_dir():
            raise DatasetError(f'{root}: dataset folder not found (real.data_root / real.environments.{n}.path)')
    return roots


def open_sequences(cfg: dict, names: list[str], tests: bool = True) -> dict[str, tuple]:
    """Raw sequences of environments `names`: name -> (train LidarSequence, [test LidarSequence], source).

    `source` identifies the raw data in cache keys. The synthetic world is generated on first use."""
    block = cfg[cfg['protocol']]
    out = {}
    if cfg['protocol'] == 'synthetic':
        from datasets.kitti import KittiSequence
        from datasets.synthetic import generate_world
        source = synthetic_source(cfg)
        world = source['world']
        layout = generate_world(Path(cfg['cache_dir']) / 'synthetic' / config_hash(world), world,
                                envs=tuple(names), progress=cfg['progress'], workers=block['world']['workers'])
        for n in names:
            root = layout[n]['root']
            out[n] = (KittiSequence(root, layout[n]['train']),
                      [KittiSequence(root, s) for s in layout[n]['test']] if tests else [],
                      {**source, 'env': n})
        return out
    for n, root in real_roots(cfg, names).items():
        e = block['environments'][n]
        options = {k: e[k] for k in ('ground_truth', 'time_offset_s', 'mount', 'blind_m') if k in e}  # MARS-LVIG's
        out[n] = (_open_real(e['loader'], root, e['train'], e),
                  [_open_real(e['loader'], root, s, e) for s in e['test']] if tests else [],
                  {'loader': e['loader'], 'loader_version': loader_class(e['loader']).version,
                   'root': str(root.resolve()), **options})
    return out


def open_trajectories(cfg: dict, names: list[str]) -> dict[str, tuple]:
    """Poses and times of environments `names`, as the sequences read them: name -> (train (poses, times),
    [test (poses, times)]); (N, 4, 4) world <- sensor poses (datasets.base), (N,) times in s. The synthetic
    world is not generated for this: its trajectories are drawn without ray casting and rounded as their files
    round them."""
    if cfg['protocol'] != 'synthetic':
        return {n: ((train.poses, train.times), [(s.poses, s.times) for s in tests])
                for n, (train, tests, _) in open_sequences(cfg, names).items()}
    from datasets.kitti import read_back
    from datasets.synthetic import session_trajectories
    world = synthetic_source(cfg)['world']
    out = {}
    for n in names:  # session 0 is the training sequence, the others the tests (as generate_world writes them)
        sessions = [read_back(*s) for s in session_trajectories(n, world)]
        out[n] = (sessions[0], sessions[1:])
    return out


def _source_key(source: dict, seq: LidarSequence) -> dict:
    """What identifies one sequence's raw data in cache keys: its environment's `source` and the sequence;
    a loader that chooses its ground truth (MARS-LVIG and HeLiPR 'auto') adds the choice it made."""
    return {**source, 'seq': seq.name, **({'ground_truth': seq.ground_truth} if hasattr(seq, 'ground_truth') else {})}


def _bev_sequence(cfg: dict, env_cfg: dict, seq: LidarSequence, source: dict) -> BevSequence:
    block = cfg[cfg['protocol']]
    return load_or_build(seq, _source_key(source, seq), bev_settings(cfg, env_cfg), Path(cfg['cache_dir']),
                         cfg['progress'], block.get('max_skip_share', MAX_SKIP_SHARE))


def load_environments(cfg: dict, names: list[str] | None = None, tests: bool = True) -> list[Environment]:
    """Environments `names` (default: the protocol order) with BEV caches built on first use."""
    block = cfg[cfg['protocol']]
    envs = []
    for n, (train_seq, test_seqs, source) in open_sequences(cfg, names or environment_names(cfg), tests).items():
        e = block['environments'][n]
        envs.append(Environment(name=n, train=_bev_sequence(cfg, e, train_seq, source),
                                tests=[_bev_sequence(cfg, e, s, source) for s in test_seqs], eval=dict(e['eval'])))
    return envs


# models.scan_context.scan_context settings in the methods.scan_context block (num_candidates is the search's)
SCAN_CONTEXT_KEYS = ('rings', 'sectors', 'max_range_m', 'lidar_height_m', 'voxel_m')


def load_scan_contexts(cfg: dict, names: list[str] | None = None) -> list[Environment]:
    """The test sequences of environments `names` (default: the protocol order) as Scan Context descriptors
    (methods.scan_context settings), on the frames their BEV caches keep, both caches built on first use;
    train is None."""
    block = cfg[cfg['protocol']]
    settings = {k: cfg['methods']['scan_context'][k] for k in SCAN_CONTEXT_KEYS}
    envs = []
    for n, (_, test_seqs, source) in open_sequences(cfg, names or environment_names(cfg)).items():
        e = block['environments'][n]
        # a sensor far above the ground (the UAV) needs its own height offset, or every bin stays empty
        env_settings = {**settings, 'lidar_height_m': e.get('scan_context_height_m', settings['lidar_height_m'])}
        tests = [load_or_build_scan_context(s, _bev_sequence(cfg, e, s, source), _source_key(source, s), env_settings,
                                            e['aggregate'], Path(cfg['cache_dir']), cfg['progress'])
                 for s in test_seqs]
        envs.append(Environment(name=n, train=None, tests=tests, eval=dict(e['eval'])))
    return envs
