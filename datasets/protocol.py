"""The environments of a run, in protocol order, each as BEV sequences (train stream + test sequences).

`load_environments(cfg)` reads `cfg['protocol']` ('synthetic' or 'real'): the synthetic world is generated
into the cache on first use and read back through the KITTI loader, exactly like real KITTI; the real
datasets are read by their native-format loaders. Either way every sequence goes through the BEV cache.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from datasets.base import DatasetError, LidarSequence
from datasets.cache import MAX_SKIP_SHARE, BevSequence, load_or_build
from utils.config import config_hash


@dataclass
class Environment:
    name: str
    train: BevSequence
    tests: list[BevSequence]
    eval: dict  # revisit_radius_m, fp_radius_m (None = revisit radius), exclusion_s


def _open_real(loader: str, root: Path, seq: str, env_cfg: dict) -> LidarSequence:
    # Imported lazily: the bag loaders need optional packages only when used.
    if loader == 'kitti':
        from datasets.kitti import KittiSequence
        return KittiSequence(root, seq)
    if loader == 'nclt':
        from datasets.nclt import NcltSequence
        return NcltSequence(root, seq)
    if loader == 'helipr':
        from datasets.helipr import HeliprSequence
        return HeliprSequence(root, seq)
    if loader == 'botanic':
        from datasets.botanic import BotanicSequence
        return BotanicSequence(root, seq)
    if loader == 'wildplaces':
        from datasets.wildplaces import WildPlacesSequence
        return WildPlacesSequence(root, seq)
    if loader == 'mars':
        from datasets.mars import MarsSequence
        return MarsSequence(root, seq, ground_truth=env_cfg['ground_truth'], time_offset_s=env_cfg['time_offset_s'])
    raise DatasetError(f'unknown loader {loader!r}')


def bev_settings(cfg: dict, env_cfg: dict) -> dict:
    g = cfg['bev']
    return {'kind': env_cfg['bev'], 'range_m': g['range_m'],
            'z_range_m': env_cfg['z_range_m'] if env_cfg['z_range_m'] is not None else g['range_m'],
            'voxel_m': g['voxel_m'], 'pixel_m': g['pixel_m'], 'density_cap': g['density_cap'],
            'height_clip_m': g['height_clip_m'], 'aggregate': env_cfg['aggregate'],
            'subsample_m': env_cfg.get('subsample_m', 0.0)}


def environment_names(cfg: dict) -> list[str]:
    return list(cfg[cfg['protocol']]['order'])


def open_sequences(cfg: dict, names: list[str], tests: bool = True) -> dict[str, tuple]:
    """Raw sequences of environments `names`: name -> (train LidarSequence, [test LidarSequence], source).

    `source` identifies the raw data in cache keys. The synthetic world is generated on first use."""
    block = cfg[cfg['protocol']]
    out = {}
    if cfg['protocol'] == 'synthetic':
        from datasets.kitti import KittiSequence
        from datasets.synthetic import generate_world
        world = {k: v for k, v in block['world'].items() if k != 'workers'}
        layout = generate_world(Path(cfg['cache_dir']) / 'synthetic' / config_hash(world), world,
                                envs=tuple(names), progress=cfg['progress'], workers=block['world']['workers'])
        for n in names:
            root = layout[n]['root']
            out[n] = (KittiSequence(root, layout[n]['train']),
                      [KittiSequence(root, s) for s in layout[n]['test']] if tests else [],
                      {'loader': 'synthetic', 'world': world, 'env': n})
        return out
    if not block['data_root']:
        raise DatasetError('real.data_root is empty: set it to the folder holding the datasets '
                           '(e.g. real.data_root=/data)')
    for n in names:
        e = block['environments'][n]
        root = Path(block['data_root']) / e['path']
        if not root.is_dir():
            raise DatasetError(f'{root}: dataset folder not found (real.data_root / real.environments.{n}.path)')
        options = {k: e[k] for k in ('ground_truth', 'time_offset_s') if k in e}  # loader options (MARS-LVIG)
        out[n] = (_open_real(e['loader'], root, e['train'], e),
                  [_open_real(e['loader'], root, s, e) for s in e['test']] if tests else [],
                  {'loader': e['loader'], 'root': str(root.resolve()), **options})
    return out


def load_environments(cfg: dict, names: list[str] | None = None, tests: bool = True) -> list[Environment]:
    """Environments `names` (default: the protocol order) with BEV caches built on first use."""
    block = cfg[cfg['protocol']]
    names = names or environment_names(cfg)
    cache, progress = Path(cfg['cache_dir']), cfg['progress']
    envs = []
    for n, (train_seq, test_seqs, source) in open_sequences(cfg, names, tests).items():
        e = block['environments'][n]
        bev = bev_settings(cfg, e)
        # a loader that chooses its ground truth (MARS-LVIG 'auto') keys the cache by the choice it made
        build = lambda s: load_or_build(s, {**source, 'seq': s.name,  # noqa: E731
                                            **({'ground_truth': s.ground_truth} if hasattr(s, 'ground_truth') else {})},
                                        bev, cache, progress, block.get('max_skip_share', MAX_SKIP_SHARE))
        envs.append(Environment(name=n, train=build(train_seq), tests=[build(s) for s in test_seqs],
                                eval=dict(e['eval'])))
    return envs
