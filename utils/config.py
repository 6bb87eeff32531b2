"""Strict YAML configuration: configs/default.yaml is the schema, experiment files and CLI overrides are deltas.

    cfg = load_config(['configs/cpu.yaml', 'configs/table2/er_m100.yaml'], ['ocl.lr=1e-4', 'seed=1'])

Rules (nanoGPT's strict configurator, without exec):
- configs/default.yaml lists every key the code reads. A delta may only set keys that exist there.
- Several delta files apply in order (a preset first, then an experiment).
- A delta file may start with `_base_: other.yaml` (or a list); bases are merged first, paths are relative
  to the file that names them.
- Types must match the default: int for int, int or float for float, bool for bool, str for str, list for
  list, mapping for mapping. A default of null marks an optional value: null, a number or a string.
- CLI overrides are `dotted.key=value`, the value parsed as YAML (`1e-4`, `true`, `[a, b]`).
- Choices (CHOICES), ranges (RANGES) and the environment orders (non-empty, each environment once, each one
  defined) are checked on the merged config, before any script does work.
Any violation raises ConfigError with one line naming the file (or `command line`) and the dotted key.
"""
from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path
from typing import Any

import yaml

REPO = Path(__file__).resolve().parents[1]
DEFAULT_PATH = REPO / 'configs' / 'default.yaml'


class ConfigError(ValueError):
    """A config file or override is invalid; the message names the file and the key."""


class _UniqueKeyLoader(yaml.SafeLoader):
    """safe_load that refuses a key given twice in one mapping (PyYAML keeps the last one silently)."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            if key in seen:
                raise yaml.constructor.ConstructorError(None, None, f'key {key!r} is given twice',
                                                        key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep)


def _read_yaml(path: Path) -> dict:
    if not path.is_file():
        raise ConfigError(f'{path}: config file not found')
    try:
        data = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)
    except UnicodeDecodeError as e:
        raise ConfigError(f'{path}: not a text file ({e.reason} at byte {e.start})') from None
    except yaml.YAMLError as e:
        mark = getattr(e, 'problem_mark', None)
        where = f' line {mark.line + 1}' if mark is not None else ''
        raise ConfigError(f'{path}{where}: invalid YAML ({getattr(e, "problem", e)})') from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f'{path}: top level must be a mapping of keys')
    return data


def _check_type(default: Any, value: Any, key: str, source: str) -> Any:
    def bad(kind: str) -> ConfigError:
        return ConfigError(f'{source}: key {key!r} must be {kind}, got {value!r}')

    if default is None:
        if value is None or isinstance(value, (int, float, str)) and not isinstance(value, bool):
            return value
        raise bad('null, a number or a string')
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise bad('true or false')
    elif isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad('an integer')
    elif isinstance(default, float):
        if isinstance(value, str):  # YAML 1.1 reads `1e-4` (no dot) as a string
            try:
                value = float(value)
            except ValueError:
                raise bad('a number') from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad('a number')
        return float(value)
    elif isinstance(default, str):
        if not isinstance(value, str):
            raise bad('a string')
    elif isinstance(default, list):
        if not isinstance(value, list):
            raise bad('a list')
    elif isinstance(default, dict):
        if not isinstance(value, dict):
            raise bad('a mapping')
    return value


def merge(base: dict, delta: dict, source: str, prefix: str = '', origins: dict | None = None) -> dict:
    """Return base updated by delta; every key of delta must exist in base with a matching type. `origins`, if
    given, records source as the origin of every dotted key that delta sets."""
    out = copy.deepcopy(base)
    for k, v in delta.items():
        key = f'{prefix}{k}'
        if k not in base:
            valid = ', '.join(sorted(base)) or '(none)'
            raise ConfigError(f'{source}: unknown key {key!r} (valid here: {valid})')
        v = _check_type(base[k], v, key, source)
        if isinstance(base[k], dict):
            out[k] = merge(base[k], v, source, key + '.', origins)
        else:
            out[k] = v
            if origins is not None:
                origins[key] = source
    return out


def origin(origins: dict, *keys: str) -> str:
    """Where the dotted keys got their values (the file or 'command line'), for a value error's prefix; a key
    that no file set has the origin of its nearest set parent, else origins['']."""
    found = []
    for key in keys:
        parts = key.split('.')
        where = next((origins[p] for p in ('.'.join(parts[:i]) for i in range(len(parts), -1, -1)) if p in origins))
        if where not in found:
            found.append(where)
    return ' and '.join(found)


def _apply_file(cfg: dict, path: Path, origins: dict, seen: tuple = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f'{path}: _base_ cycle')
    data = _read_yaml(path)
    bases = data.pop('_base_', [])
    bases = [bases] if isinstance(bases, str) else bases
    if not isinstance(bases, list) or not all(isinstance(b, str) and b for b in bases):
        raise ConfigError(f'{path}: _base_ must be a file name or a list of them, got {bases!r}')
    for b in bases:
        if not (path.parent / b).is_file():
            raise ConfigError(f'{path}: _base_ {b!r} not found (looked for {path.parent / b})')
        cfg = _apply_file(cfg, path.parent / b, origins, seen + (path,))
    return merge(cfg, data, str(path), origins=origins)


def parse_override(item: str) -> tuple[list[str], Any]:
    if '=' not in item:
        raise ConfigError(f'command line: override {item!r} must look like key.sub=value')
    key, raw = item.split('=', 1)
    try:
        value = yaml.safe_load(raw) if raw.strip() else ''
    except yaml.YAMLError:
        value = raw
    return key.strip().split('.'), value


# Keys whose value must be one of a few words; '*' matches any key at that level.
CHOICES = {
    'device': ('auto', 'cpu', 'cuda'),
    'precision': ('fp32', 'tf32', 'bf16'),
    'protocol': ('synthetic', 'real'),
    'pretrain.environments': ('first', 'all'),
    'synthetic.environments.*.bev': ('density', 'height'),
    'real.environments.*.bev': ('density', 'height'),
    'real.environments.*.loader': ('kitti', 'nclt', 'helipr', 'botanic', 'wildplaces', 'mars'),
    'real.environments.*.ground_truth': ('auto', 'rtk', 'tum'),
    'real.environments.*.mount': ('nadir', 'nadir_z_aft', 'nadir_z_left', 'nadir_z_right', 'level'),
    'loop_closure.odometry': ('auto', 'kiss_icp', 'given'),
    'loop_closure.learning': ('frozen', 'sync', 'background'),
}

# Allowed ranges of numeric keys ('*' as in CHOICES; null values, where allowed, are not checked). A rule is
# one or more conditions joined by ' and ': '>= 1', '> 0', 'in [0, 1)' (a bracket includes its bound, a
# parenthesis excludes it), 'even'. The error message quotes the rule.
RANGES = {
    'seed': '>= 0', 'num_threads': '>= 0',
    'bev.range_m': '> 0', 'bev.voxel_m': '> 0', 'bev.pixel_m': '> 0', 'bev.density_cap': '>= 1',
    'bev.height_clip_m': '> 0',
    'model.rotations': '>= 1', 'model.width': '>= 1', 'model.num_clusters': '>= 1',
    'pretrain.epochs': '>= 0', 'pretrain.lr': '> 0', 'pretrain.batch_tuples': '>= 1', 'pretrain.negatives': '>= 1',
    'pretrain.pos_radius_m': '> 0', 'pretrain.neg_radius_m': '> 0', 'pretrain.margin': '>= 0',
    'pretrain.max_queries': '>= 0', 'pretrain.eval_every': '>= 0', 'pretrain.seed': '>= 0',
    'pretrain.num_threads': '>= 0',
    'ocl.stream_batch': '>= 1', 'ocl.steps_per_batch': '>= 1', 'ocl.batch_size': '>= 1', 'ocl.lr': '> 0',
    'ocl.ckpt_every': '>= 0', 'ocl.eval_batch': '>= 1',
    'memory.size': '>= 2 and even', 'memory.tau_min_m': '>= 0', 'memory.tau_pos_m': '> 0', 'memory.tau_neg_m': '>= 0',
    'memory.negatives': '>= 1', 'memory.margin': '>= 0', 'memory.refresh_every': '>= 1',
    'methods.*.weight': '>= 0', 'methods.*.replay_ratio': 'in [0, 1]',
    'methods.lwf.temperature': '> 0', 'methods.ewcpp.alpha': 'in (0, 1]', 'methods.ewcpp.update_every': '>= 1',
    'methods.agem.ref_batch': '>= 0', 'methods.joint.epochs': '>= 1', 'methods.incloud.margin': '>= 0',
    'methods.oclplace.pca_dim': '>= 1', 'methods.oclplace.forget_every': '>= 1', 'methods.oclplace.gamma_s': '>= 0',
    'methods.oclplace.ltm_share': 'in [0, 1]', 'methods.oclplace.ltm_budget': '>= 0',
    'methods.oclplace.current_share': 'in [0, 1]',
    'methods.scan_context.rings': '>= 1', 'methods.scan_context.sectors': '>= 1',
    'methods.scan_context.max_range_m': '> 0', 'methods.scan_context.voxel_m': '>= 0',
    'methods.scan_context.num_candidates': '>= 1',
    'synthetic.world.seed': '>= 0', 'synthetic.world.length_scale': '> 0', 'synthetic.world.frame_spacing_m': '> 0',
    'synthetic.world.azimuth_scale': 'in (0, 1]', 'synthetic.world.noise_scale': '>= 0',
    'synthetic.world.dropout_prob': 'in [0, 1)', 'synthetic.world.workers': '>= 1',
    '*.environments.*.z_range_m': '> 0', '*.environments.*.aggregate': '>= 1',
    'real.environments.*.subsample_m': '>= 0', 'real.max_skip_share': 'in [0, 1]',
    'real.environments.*.blind_m': '>= 0',
    '*.environments.*.eval.revisit_radius_m': '>= 0', '*.environments.*.eval.fp_radius_m': '>= 0',
    '*.environments.*.eval.exclusion_s': '>= 0', '*.environments.*.eval.min_support': '>= 1',
    'loop_closure.exclusion_s': '>= 0', 'loop_closure.threshold': '>= 0', 'loop_closure.top_k': '>= 1',
    'loop_closure.kiss_icp.*': '> 0', 'loop_closure.publish_every': '>= 1',
    'loop_closure.max_lag_frames': '>= 1', 'loop_closure.report_window': '>= 1',
    'loop_closure.verify.voxel_m': '> 0', 'loop_closure.verify.max_range_m': '> 0',
    'loop_closure.verify.ground_m': '>= 0', 'loop_closure.verify.max_points': '>= 3',
    'loop_closure.verify.iterations': '>= 1',
    'loop_closure.verify.max_corr_m': '> 0', 'loop_closure.verify.inlier_m': '> 0',
    'loop_closure.verify.min_fitness': 'in [0, 1]', 'loop_closure.verify.max_rmse_m': '> 0',
    'loop_closure.verify.max_translation_m': '>= 0',
}

# Folders the scripts write into: '' would mean the current directory, filling it with caches and run files.
FOLDERS = ('run_dir', 'cache_dir', 'pretrain.run_dir')


def _find(cfg: dict, pattern: str) -> list[tuple[str, dict, str]]:
    """(dotted key, its parent mapping, leaf) for every key of cfg that the dotted pattern matches."""
    nodes = [('', cfg)]
    *parents, leaf = pattern.split('.')
    for part in parents:
        nodes = [(f'{p}{k}.', v) for p, n in nodes for k, v in n.items() if part in ('*', k) and isinstance(v, dict)]
    return [(p + k, n, k) for p, n in nodes for k in n if leaf in ('*', k)]


def _in_range(value: float, rule: str) -> bool:
    """Whether value meets every condition of a RANGES rule."""
    for cond in rule.split(' and '):
        if cond == 'even':
            ok = value % 2 == 0
        elif cond.startswith('>= '):
            ok = value >= float(cond[3:])
        elif cond.startswith('> '):
            ok = value > float(cond[2:])
        else:  # 'in [lo, hi)'
            lo, hi = (float(b) for b in cond[4:-1].split(','))
            ok = (lo <= value if cond[3] == '[' else lo < value) and (value <= hi if cond[-1] == ']' else value < hi)
        if not ok:
            return False
    return True


def _check_values(cfg: dict, origins: dict) -> None:
    """Choices, ranges, folders and cross-key rules; each error starts with where the bad value was set."""
    def bad(keys: tuple, text: str) -> ConfigError:
        return ConfigError(f'{origin(origins, *keys)}: {text}')

    for pattern, allowed in CHOICES.items():
        for key, node, leaf in _find(cfg, pattern):
            if node[leaf] not in allowed:
                raise bad((key,), f'key {key!r} must be one of {", ".join(allowed)}, got {node[leaf]!r}')
    for pattern, rule in RANGES.items():
        for key, node, leaf in _find(cfg, pattern):
            value = node[leaf]
            if isinstance(value, str):  # a null default also admits strings; YAML 1.1 reads `1e3` as one
                try:
                    value = node[leaf] = float(value)
                except ValueError:
                    raise bad((key,), f'key {key!r} must be a number ({rule}), got {node[leaf]!r}') from None
            if value is not None and not _in_range(value, rule):
                raise bad((key,), f'key {key!r} must be {rule}, got {node[leaf]!r}')
    for pattern in FOLDERS:
        for key, node, leaf in _find(cfg, pattern):
            if not node[leaf].strip():
                raise bad((key,), f'key {key!r} must name a folder, got {node[leaf]!r}')
    mem = cfg['memory']
    if mem['tau_min_m'] > mem['tau_pos_m']:
        raise bad(('memory.tau_min_m', 'memory.tau_pos_m'), f'keys memory.tau_min_m ({mem["tau_min_m"]}) and '
                  f'memory.tau_pos_m ({mem["tau_pos_m"]}) must satisfy tau_min_m <= tau_pos_m')
    env = cfg['loop_closure']['environment']
    if env and env not in cfg[cfg['protocol']]['environments']:
        raise bad(('loop_closure.environment', 'protocol'), f'key loop_closure.environment names {env!r}, which '
                  f'is not in {cfg["protocol"]}.environments')
    for name in ('synthetic', 'real'):
        order, where = cfg[name]['order'], (f'{name}.order',)
        if not order:
            raise bad(where, f'key {name}.order must name at least one environment')
        for i, env in enumerate(order):
            if env not in cfg[name]['environments']:
                raise bad(where, f'key {name}.order names {env!r}, which is not in {name}.environments')
            if env in order[:i]:
                raise bad(where, f'key {name}.order names {env!r} twice')


def split_args(items: list[str]) -> tuple[list[str], list[str]]:
    """Command-line words -> (config files, dotted overrides): a word with '=' is an override."""
    return [i for i in items if '=' not in i], [i for i in items if '=' in i]


def load_config(paths: str | Path | list | None = None, overrides: list[str] = (), base: dict | None = None,
                base_origins: dict | None = None, origins_out: dict | None = None) -> dict:
    """default.yaml (or `base`, a config that load_config made, whose keys' origins errors name from
    base_origins: dotted key -> source, '' for the rest), then each delta file (with its _base_ chain) in order,
    then dotted overrides. origins_out, if given, receives where each key was set, for a script's own checks
    of the config to name (`origin`)."""
    cfg = copy.deepcopy(base) if base is not None else _read_yaml(DEFAULT_PATH)
    origins = dict(base_origins or {'': str(DEFAULT_PATH)})  # dotted key -> where it was set
    for path in [paths] if isinstance(paths, (str, Path)) else (paths or []):
        if '/' not in str(path) and Path(path).suffix not in ('.yaml', '.yml') and not Path(path).is_file():
            raise ConfigError(f"{Path(path).resolve()}: config file not found (an override needs '=', e.g. "
                              "memory.size=500)")  # a bare key, taken for a file
        cfg = _apply_file(cfg, Path(path), origins)
    for item in overrides:
        keys, value = parse_override(item)
        delta: Any = value
        for k in reversed(keys):
            delta = {k: delta}
        cfg = merge(cfg, delta, 'command line', origins=origins)
    _check_values(cfg, origins)
    if origins_out is not None:
        origins_out.update(origins)
    return cfg


# What a checkpoint's stored config contributes besides its network: the data it was trained and evaluated on.
# The rest (method, memories, online settings, loop_closure, seed, device, ...) belongs to the run that wrote
# the checkpoint, not to its weights: an offline model in the shared cache stores whichever run built it, and
# a detector built from it must not inherit that run's method (a source-only lead run's model gave a loop
# detector that never learned).
CHECKPOINT_DATA_KEYS = ('protocol', 'synthetic', 'real', 'cache_dir')


def checkpoint_config(ckpt: str | Path, trained: dict, files: list[str], overrides: list[str],
                      origins_out: dict | None = None) -> dict:
    """default.yaml with the data keys of a checkpoint's stored config (`trained`; CHECKPOINT_DATA_KEYS), then
    files and overrides. The network and the images it was trained on (global BEV geometry and each
    environment's kind, z crop and aggregation) always stay the checkpoint's: other images would not fit its
    weights. origins_out: as load_config's, with those kept keys the checkpoint's."""
    from utils.io import CheckpointError
    defaults = load_config()
    try:
        base = stored_config(trained, str(ckpt))
    except ConfigError as e:
        raise CheckpointError(f'{ckpt}: its config is not a config of this repository ({e})') from None
    base = {k: base[k] if k in CHECKPOINT_DATA_KEYS + ('model', 'bev') else defaults[k] for k in defaults}
    source = f'the config stored in {ckpt}'
    stored = {k: source for k in CHECKPOINT_DATA_KEYS + ('model', 'bev')}
    origins: dict = {}
    cfg = load_config(files, overrides, base=base, base_origins={'': str(DEFAULT_PATH), **stored},
                      origins_out=origins)
    cfg['model'], cfg['bev'] = base['model'], base['bev']
    kept = ['model', 'bev']
    for name, env in cfg[cfg['protocol']]['environments'].items():
        old = base[cfg['protocol']]['environments'].get(name)
        if old:
            env.update({k: old[k] for k in ('bev', 'z_range_m', 'aggregate')})
            kept += [f'{cfg["protocol"]}.environments.{name}.{k}' for k in ('bev', 'z_range_m', 'aggregate')]
    if origins_out is not None:  # a kept key, and all below it, comes from the checkpoint whatever a file said
        below = tuple(p + '.' for p in kept)
        origins_out.update({k: v for k, v in origins.items() if k not in kept and not k.startswith(below)})
        origins_out.update(dict.fromkeys(kept, source))
    return cfg


def stored_config(stored: dict, source: str) -> dict:
    """A resolved config saved with a checkpoint, on today's default.yaml: keys added since it was written take
    their defaults, so a new key alone does not stop a resume or a load; a key since removed or retyped is a
    ConfigError naming it."""
    return merge(load_config(), stored, source)


def leaves(tree: dict, prefix: str = '') -> dict:
    """{dotted key: value} of every leaf of a nested config."""
    out = {}
    for key, sub in tree.items():
        out.update(leaves(sub, f'{prefix}{key}.') if isinstance(sub, dict) and sub else {f'{prefix}{key}': sub})
    return out


def run_settings(cfg: dict) -> dict:
    """leaves() of what an online run of cfg reads: every config holds every method's block, both protocols'
    blocks and the SLAM detector's, so the other methods' blocks (methods.<name> of another name), the other
    protocol's block and loop_closure are left out. The resume and finished-run checks of run_ocl.py and the
    reports' one-setting check of a table cell compare these."""
    method = cfg.get('method', {}).get('name')
    skip = [f'methods.{m}' for m in cfg.get('methods', {}) if m != method] + ['loop_closure']
    skip += [p for p in ('synthetic', 'real') if 'protocol' in cfg and p != cfg['protocol']]
    return {k: v for k, v in leaves(cfg).items() if not any(k == f or k.startswith(f + '.') for f in skip)}


def save_config(cfg: dict, path: Path) -> None:
    from utils.io import atomic_write_text
    atomic_write_text(path, yaml.safe_dump(cfg, sort_keys=False))


def config_hash(cfg: dict, n: int = 8) -> str:
    """Short stable hash of a (sub-)config, used to key caches and run directories."""
    return hashlib.sha1(json.dumps(cfg, sort_keys=True, default=str).encode()).hexdigest()[:n]
