"""The paper's figures from finished runs (Fig. 3, F1 heatmaps) and from the aerial scans (Fig. 2), as PNG + PDF.

    python plots.py fig3 runs/table2 --memory-size 500 --out figures   # Fig. 3 top and bottom
    python plots.py heatmaps runs/table2 --out figures                 # the F1 matrix of every method
    python plots.py fig2 configs/cpu.yaml --out figures                # Fig. 2 on the synthetic aerial env

fig3 and heatmaps read only results.json files of runs with `done` (the F1 matrix F1[i][j]: after step i, on
environment j; row 0 = the offline model) and show mean ± std over seeds, in %; with one seed there is no
std, so no band, error bar or '±', and every title says how many seeds. Methods carry their paper names
(e.g. 'OCLPlace [a], M = 500'). fig2 takes run_ocl.py's config arguments and draws, for a few scans of the
aerial environment (the one with height BEV images), the density image (Eq. 3) above the height image
(Eq. 4-6) of the same aggregated scans, in metres around the sensor, with colour bars and the share of
occupied pixels at the density image's maximum (density saturates with aggregation and coarse pixels). Figures are drawn on
matplotlib's Agg canvas (matplotlib.figure.Figure, no pyplot state), so no display is needed.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from datasets.base import aggregate
from datasets.protocol import bev_settings, open_sequences
from models.bev import density_image, height_image
from utils.records import (SWITCHES, TABLE3_ROWS, beyond_paper, beyond_paper_note, load_records, one_per_seed, setting,
                           switches)
from utils.config import load_config, split_args

# Display names in the paper's row order (as tables.py's; entry scripts do not import each other).
METHOD_NAMES = {'scan_context': 'Scan Context', 'source_only': 'Source-only', 'joint': 'Joint', 'finetune': 'Fine-tuning',
                'lwf': 'LwF', 'ewcpp': 'EWC++', 'agem': 'A-GEM', 'er': 'ER', 'incloud': 'InCloud', 'oclplace': 'OCLPlace'}
NO_MEMORY = ('scan_context', 'source_only', 'joint')  # reference rows: they store nothing, so their runs have no M


class PlotError(ValueError):
    """The runs or arguments cannot make the requested figure; the message says which."""


def existing(roots: list[Path]) -> list[Path]:
    """The run folders or record files (collect.py) given on the command line; a missing one is an error,
    not an empty set of runs."""
    missing = [str(r) for r in roots if not Path(r).exists()]
    if missing:
        raise PlotError(f'run folder not found: {", ".join(missing)}')
    return roots


def save(fig: Figure, out: Path, stem: str) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f'{stem}.{ext}' for ext in ('png', 'pdf')]
    for path in paths:
        fig.savefig(path, dpi=150, bbox_inches='tight')
    return paths


def matrices(records: list[dict]) -> tuple[np.ndarray, list[str]]:
    """F1 matrices of runs on the same environments -> (n_runs, T, T) in %, and the environment names."""
    envs = records[0]['envs']
    for rec in records:
        if rec['envs'] != envs:
            raise PlotError(f'{rec["_dir"]} has environments {rec["envs"]}, others {envs}')
    return 100.0 * np.array([r['f1'] for r in records], dtype=np.float64), envs


def variant(rec: dict) -> str:
    """File-name key of a run's method: e.g. er_m200, oclplace_m500, oclplace_m500_a (Table III row [a]);
    the reference rows (NO_MEMORY) have no memory, so no M; a run beyond the paper (records.beyond_paper) its
    setting's name, so that it never joins the paper method's runs."""
    if beyond_paper(rec):
        return setting(rec)
    if rec['method'] in NO_MEMORY:
        return rec['method']
    name = f'{rec["method"]}_m{rec["memory_size"]}'
    flags = switches(rec)
    if rec['method'] != 'oclplace' or all(flags):
        return name
    tag = next((t.strip('[]') for t, f in TABLE3_ROWS.items() if f == flags), None)
    return f'{name}_{tag or "-".join(f"no_{s}" for s, on in zip(SWITCHES, flags) if not on)}'


def display_name(rec: dict) -> str:
    """A run's method as a paper figure names it: 'Source-only', 'ER, M = 200', 'OCLPlace [a], M = 500'."""
    name = METHOD_NAMES.get(rec['method'], rec['method'])
    if beyond_paper(rec):
        name += f' ({setting(rec)})'
    if rec['method'] in NO_MEMORY:
        return name
    if beyond_paper(rec):
        return f'{name}, M = {rec["memory_size"]}'
    flags = switches(rec)
    if rec['method'] == 'oclplace' and not all(flags):
        tag = next((t for t, f in TABLE3_ROWS.items() if f == flags), None)
        name += f' {tag} (Table III)' if tag else ' (' + ', '.join(f'no {s.replace("_", " ")}' for s, on in
                                                      zip(SWITCHES, flags) if not on) + ')'
    return f'{name}, M = {rec["memory_size"]}'


def seeds_text(counts: list[int]) -> str:
    """'1 seed', 'mean ± std over 3 seeds' or 'mean ± std over 1-5 seeds' for runs per curve/cell."""
    lo, hi = min(counts), max(counts)
    if hi == 1:
        return '1 seed'
    return f'mean ± std over {lo}{f"-{hi}" if hi > lo else ""} seeds'


def mean_std(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sample std (ddof = 1, as tables.py; 0 for one run) over axis 0 (the seeds)."""
    std = values.std(0, ddof=1) if len(values) > 1 else np.zeros(values.shape[1:])
    return values.mean(0), std


# ==== Fig. 3 ====

def fig3(records: list[dict], memory_size: int, env: int = 0) -> Figure:
    """Top: F1 on environment `env` after each step; bottom: final F1 on each environment (grouped bars).

    Every method found at memory size `memory_size` (OCLPlace with all components on), in the paper's order;
    the reference rows (Scan Context, source-only) store nothing, so any of their runs counts; runs beyond the
    paper are left out, as in Table II. The paper's Fig. 3 shows source-only, fine-tuning and OCLPlace; the
    demo's ER is drawn too.
    """
    note = beyond_paper_note([r for r in records if r['method'] in METHOD_NAMES], 'Fig. 3')
    if note:
        print(note, file=sys.stderr)
    groups = {m: one_per_seed([r for r in records if r['method'] == m and not beyond_paper(r) and (
        m in NO_MEMORY or (r['memory_size'] == memory_size and all(switches(r))))], f'Fig. 3, {m}',
        ('memory',) if m in NO_MEMORY else ()) for m in METHOD_NAMES}
    groups = {m: rs for m, rs in groups.items() if rs}
    if not set(groups) - set(NO_MEMORY):  # the reference rows alone are no Fig. 3
        found = sorted({r['memory_size'] for r in records if r['method'] in METHOD_NAMES
                        and r['method'] not in NO_MEMORY and not beyond_paper(r) and all(switches(r))} - {memory_size})
        raise PlotError(f'no finished {", ".join(m for m in METHOD_NAMES if m not in NO_MEMORY)} runs at '
                        f'M = {memory_size}' + (f' (found M = {", ".join(map(str, found))}: choose one with '
                                                '--memory-size)' if found else ''))
    mats, envs = matrices([r for rs in groups.values() for r in rs])
    if not 0 <= env < len(envs):
        raise PlotError(f'--env {env} is not in [0, {len(envs) - 1}] ({", ".join(envs)})')
    fig = Figure(figsize=(8.5, 6.5), layout='constrained')
    top, bottom = fig.subplots(2, 1)
    steps = np.arange(len(envs))
    width = 0.8 / len(groups)
    start = 0
    counts = {len(rs) for rs in groups.values()}
    for k, (method, runs) in enumerate(groups.items()):
        m = mats[start:start + len(runs)]  # (n_seeds, T, T)
        start += len(runs)
        several = len(runs) > 1  # one seed has no std: no band, no error bar
        # each curve's seed count where the curves have different ones (the titles give the range)
        label = METHOD_NAMES[method] + (f' (n = {len(runs)})' if len(counts) > 1 else '')
        mean, std = mean_std(m[:, :, env])
        line, = top.plot(steps, mean, marker='o', label=label)
        if several:  # in its curve's colour: bands and lines draw from separate colour cycles
            top.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
        mean, std = mean_std(m[:, -1])
        bottom.bar(steps + (k - (len(groups) - 1) / 2) * width, mean, width, yerr=std if several else None,
                   capsize=2, label=label, color=line.get_color())
    seeds = seeds_text([len(rs) for rs in groups.values()])
    top.set(xticks=steps, xticklabels=envs, xlabel='after training on', ylabel=f'max F1 on {envs[env]} (%)',
            title=f'F1 on {envs[env]} after each training step (M = {memory_size}; {seeds})')
    bottom.set(xticks=steps, xticklabels=envs, xlabel='evaluated on', ylabel='max F1 (%)',
               title=f'F1 on each environment after the final step ({seeds})')
    bottom.set_ylim(0, 105)
    # one legend for both panels, right of them: with the nine rows of make quick a legend inside the top
    # panel covered its curves
    fig.legend(*top.get_legend_handles_labels(), loc='outside right upper')
    for ax in (top, bottom):
        ax.grid(alpha=0.3)
    return fig


# ==== F1 heatmaps ====

def heatmap(records: list[dict], title: str) -> Figure:
    """Mean (± std) F1 matrix of one method over its seeds: rows = after step i, columns = environment j."""
    mats, envs = matrices(records)
    mean, std = mean_std(mats)
    fig = Figure(figsize=(1.1 * len(envs) + 2.0, 1.0 * len(envs) + 1.2), layout='constrained')
    ax = fig.subplots()
    image = ax.imshow(mean, cmap='viridis', vmin=0.0, vmax=100.0)
    for i, j in np.ndindex(mean.shape):
        text = f'{mean[i, j]:.1f}\n±{std[i, j]:.1f}' if len(records) > 1 else f'{mean[i, j]:.1f}'
        ax.text(j, i, text, ha='center', va='center', fontsize=7, color='white' if mean[i, j] < 60 else 'black')
    ax.set(xticks=range(len(envs)), xticklabels=envs, yticks=range(len(envs)), yticklabels=envs,
           xlabel='evaluated on', ylabel='after training on',
           title=f'{title}: max F1 (%), {seeds_text([len(records)])}')
    fig.colorbar(image, ax=ax, shrink=0.8, label='max F1 (%)')
    return fig


# ==== Fig. 2 ====

def open_aerial(cfg: dict):
    """The training sequence of the protocol's aerial environment (the one with height BEV images)."""
    block = cfg[cfg['protocol']]
    name = next((n for n in block['order'] if block['environments'][n]['bev'] == 'height'), None)
    if name is None:
        raise PlotError(f'{cfg["protocol"]}.environments has no environment with bev: height')
    env_cfg = block['environments'][name]
    seq = open_sequences(cfg, [name], tests=False)[name][0]
    return seq, bev_settings(cfg, env_cfg)


def bev_pairs(seq, indices: list[int], bev: dict) -> tuple[np.ndarray, np.ndarray]:
    """Density and height images (K, S, S) uint8 of scans `indices`, each aggregated over its latest
    bev['aggregate'] scans (causal, datasets.base.aggregate) and cropped/voxelised with the `bev` geometry."""
    geometry = {k: bev[k] for k in ('range_m', 'voxel_m', 'pixel_m', 'z_range_m')}
    density, height = [], []
    for i in indices:
        points = aggregate(seq, i, bev['aggregate'])
        density.append(density_image(points, cap=bev['density_cap'], **geometry))
        height.append(height_image(points, height_clip_m=bev['height_clip_m'], **geometry))
    return np.stack(density), np.stack(height)


def fig2(density: np.ndarray, height: np.ndarray, indices: list[int], name: str, bev: dict) -> Figure:
    """Top row: density BEV images; bottom row: height BEV images of the same scans (paper Fig. 2).

    Images are drawn in metres around the sensor (up = x forward, left = y left, as models.bev lays them out),
    in their 0-1 image scale (uint8 / 255): density = capped point count / the image's largest, height = mean
    height above the lowest centroid / min(tallest, height_clip_m) (Eq. 6). Each density panel says how many
    occupied pixels sit at that largest count.
    """
    r = bev['range_m']
    extent = (r, -r, -r, r)  # (left, right, bottom, top) in m: column = -y, row = -x
    fig = Figure(figsize=(2.4 * len(indices) + 1.2, 5.2), layout='constrained')
    axes = fig.subplots(2, len(indices), squeeze=False)
    rows = ((density, 'density', 'magma', f'point count / image max\n(count capped at {bev["density_cap"]})'),
            (height, 'height', 'viridis', f'height / h_max\n(h_max <= {bev["height_clip_m"]:g} m)'))
    for row, (images, kind, cmap, scale) in enumerate(rows):
        for k, i in enumerate(indices):
            ax = axes[row, k]
            image = ax.imshow(images[k] / 255.0, cmap=cmap, vmin=0.0, vmax=1.0, extent=extent)
            title = f'{kind}, scan {i}'
            if kind == 'density':
                occupied = images[k] > 0
                full = np.count_nonzero(images[k] == 255) / max(1, np.count_nonzero(occupied))
                title += f'\n{100 * full:.0f} % of occupied pixels at max'
            ax.set_title(title, fontsize=9)
            ax.tick_params(labelsize=7)
            if k == 0:
                ax.set_ylabel('x, forward (m)', fontsize=8)
            if row == 1:
                ax.set_xlabel('y, left (m)', fontsize=8)
        bar = fig.colorbar(image, ax=axes[row, :].tolist(), shrink=0.9)
        bar.set_label(scale, fontsize=8)
    fig.suptitle(f'Density-based (top, Eq. 3) vs height-based (bottom, Eq. 4-6) BEV images of {name}, '
                 f'{bev["aggregate"]} scans aggregated, {bev["pixel_m"]:g} m pixels')
    return fig


def get_args_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest='figure', required=True)
    for name, text in (('fig3', 'Fig. 3: F1 on one environment after each step, and final F1 per environment'),
                       ('heatmaps', 'the mean F1 matrix of every method (and M) found, one figure each')):
        s = sub.add_parser(name, help=text, description=text)
        s.add_argument('roots', nargs='+', type=Path, help='folders searched for finished runs, e.g. runs/table2')
        s.add_argument('--protocol', help='synthetic or real (default: the only one found in the runs)')
        s.add_argument('--out', type=Path, default=Path('figures'), help='output folder (default: figures)')
    sub.choices['fig3'].add_argument('--memory-size', type=int, default=500,
                                     help='M of the fine-tuning and OCLPlace runs (default: 500, Sec. V-F)')
    sub.choices['fig3'].add_argument('--env', type=int, default=0,
                                     help='environment of the top plot (default: 0, the offline one as in the paper)')
    s = sub.add_parser('fig2', help='Fig. 2: density vs height BEV images of the same aerial scans')
    s.add_argument('args', nargs='*', metavar='CONFIG.yaml | key=value',
                   help='run_ocl.py config arguments, e.g. configs/cpu.yaml (or protocol=real real.data_root=/data)')
    s.add_argument('--frames', type=int, default=4, help='scans shown, evenly spaced over the sequence (default: 4)')
    s.add_argument('--out', type=Path, default=Path('figures'), help='output folder (default: figures)')
    return p


def main(argv: list[str] | None = None) -> int:
    args = get_args_parser().parse_args(argv)
    if args.out.exists() and not args.out.is_dir():
        raise PlotError(f'--out {args.out}: is a file; give the folder the figures go to')
    written = []
    if args.figure == 'fig2':
        cfg = load_config(*split_args(args.args))
        seq, bev = open_aerial(cfg)
        if not 1 <= args.frames <= len(seq):
            raise PlotError(f'--frames must be in [1, {len(seq)}] (scans in {seq.name})')
        # Evenly spaced scans, starting where a full aggregation window exists.
        indices = np.linspace(min(bev['aggregate'] - 1, len(seq) - 1), len(seq) - 1, args.frames).round()
        indices = [int(i) for i in indices]
        written += save(fig2(*bev_pairs(seq, indices, bev), indices, seq.name, bev), args.out,
                        f'fig2_{cfg["protocol"]}')
    else:
        records = load_records(existing(args.roots))
        if not records:
            raise PlotError(f'no finished runs (results.json next to done) under {", ".join(map(str, args.roots))}')
        protocols = sorted({r['protocol'] for r in records})
        protocol = args.protocol or (protocols[0] if len(protocols) == 1 else None)
        if protocol is None:
            raise PlotError(f'runs of several protocols ({", ".join(protocols)}): choose one with --protocol')
        records = [r for r in records if r['protocol'] == protocol]
        if not records:
            raise PlotError(f'no finished {protocol} runs under {", ".join(map(str, args.roots))}')
        if args.figure == 'fig3':
            written += save(fig3(records, args.memory_size, args.env), args.out,
                            f'fig3_{protocol}_m{args.memory_size}')
        else:
            for key in sorted({variant(r) for r in records}):
                runs = one_per_seed([r for r in records if variant(r) == key], f'heatmap {key}')
                written += save(heatmap(runs, display_name(runs[0])), args.out, f'heatmap_{protocol}_{key}')
    print('\n'.join(map(str, written)))
    return 0


if __name__ == '__main__':
    try:
        sys.exit(main())
    except (ValueError, OSError) as e:  # PlotError, RecordError, ConfigError, DatasetError are ValueErrors
        sys.exit(f'error: {e}')
