"""Build every BEV cache of a protocol once (the synthetic world is generated first), so that later online
runs never re-parse scans or bags. Optional: the scripts also build missing caches on first use.

    python prepare.py                                   # synthetic world, paper geometry
    python prepare.py configs/cpu.yaml                  # synthetic world, CPU preset
    python prepare.py protocol=real real.data_root=/data
"""
from __future__ import annotations

import sys

from datasets.base import DatasetError
from datasets.protocol import load_environments
from utils.config import ConfigError, load_config, split_args


def main(argv=None) -> None:
    files, overrides = split_args(sys.argv[1:] if argv is None else argv)
    cfg = load_config(files, overrides)
    for env in load_environments(cfg):
        seqs = [env.train, *env.tests]
        print(f'{env.name}: ' + ', '.join(f'{s.name} {len(s)} frames {s.images.shape[1]}x{s.images.shape[2]}'
                                          for s in seqs))


if __name__ == '__main__':
    try:
        main()
    except (ConfigError, DatasetError, ValueError) as e:
        sys.exit(f'error: {e}')
