"""plots.py on the committed fake runs (hand-made F1 matrices) and on a small in-memory aerial sequence."""
from pathlib import Path

import numpy as np
import pytest

import plots
from tables import load_records

RUNS = Path(__file__).parent / 'fixtures' / 'runs'


def test_fig3_has_one_line_band_and_bar_group_per_method():
    fig = plots.fig3(load_records([RUNS]), memory_size=100)
    top, bottom = fig.axes
    methods = ['Source-only', 'Fine-tuning', 'ER', 'OCLPlace']  # every method found, in the paper's order
    assert [line.get_label() for line in top.get_lines()] == methods
    assert [t.get_text() for t in fig.legends[0].get_texts()] == methods and top.get_legend() is None
    # Fine-tuning on env 0: seeds [.80 .60 .50] and [.82 .66 .56] -> mean per step, in %.
    np.testing.assert_allclose(top.get_lines()[1].get_ydata(), [81.0, 63.0, 53.0])
    assert len(top.collections) == 4  # the mean ± std bands
    bars = [p.get_height() for p in bottom.patches]
    assert len(bars) == 12  # 4 methods x 3 environments
    # OCLPlace final rows [.79 .79 .88] and [.80 .80 .90].
    np.testing.assert_allclose(bars[9:], [79.5, 79.5, 89.0])
    assert [t.get_text() for t in bottom.get_xticklabels()] == ['roads', 'campus', 'city']


def test_fig3_bands_and_bars_take_their_curves_colours_and_uneven_seeds_are_counted():
    """One seed of Fine-tuning (no band) beside two of the others: a band drawn from the patch cycle would
    take the next method's colour; the legend says how many seeds each curve has."""
    from matplotlib.colors import to_rgba
    records = load_records([RUNS])
    drop = next(r for r in records if r['method'] == 'finetune' and r['memory_size'] == 100)
    top, bottom = plots.fig3([r for r in records if r is not drop], memory_size=100).axes
    lines = top.get_lines()
    assert [line.get_label() for line in lines] == ['Source-only (n = 2)', 'Fine-tuning (n = 1)', 'ER (n = 2)',
                                                    'OCLPlace (n = 2)']
    bands = [to_rgba(c.get_facecolor()[0], 1.0) for c in top.collections]
    assert bands == [to_rgba(lines[k].get_color()) for k in (0, 2, 3)]
    per_method = [bottom.patches[3 * k].get_facecolor() for k in range(4)]
    assert per_method == [to_rgba(line.get_color()) for line in lines]


def test_a_run_beyond_the_paper_is_its_own_heatmap_and_not_in_fig3():
    records = load_records([RUNS])
    oclplace = next(r for r in records if r['method'] == 'oclplace' and r['memory_size'] == 100)
    methods = {**oclplace['config'].get('methods', {})}
    methods['oclplace'] = {**methods.get('oclplace', {}), 'current_share': 0.5}  # the extension's setting
    extra = {**oclplace, 'seed': 9, 'f1': [[0.0] * 3] * 3, 'config': {**oclplace['config'], 'methods': methods},
             'run': 'oclplace_current_m100/s9'}
    assert plots.variant(extra) == 'oclplace_current_m100'
    assert plots.display_name(extra) == 'OCLPlace (oclplace_current_m100), M = 100'
    before, after = plots.fig3(records, memory_size=100), plots.fig3(records + [extra], memory_size=100)
    np.testing.assert_array_equal(after.axes[0].get_lines()[3].get_ydata(), before.axes[0].get_lines()[3].get_ydata())


def test_fig3_without_runs_at_that_memory_size_names_the_sizes_there_are():
    # the reference rows alone, under an "M = 1000" title, would look like a figure of that budget
    with pytest.raises(plots.PlotError, match=r'no finished .* runs at M = 1000 \(found M = 100, 200, 500: choose '
                                              r'one with --memory-size\)'):
        plots.fig3(load_records([RUNS]), memory_size=1000)


def test_heatmap_shows_the_mean_matrix():
    runs = [r for r in load_records([RUNS]) if plots.variant(r) == 'er_m100']
    image = plots.heatmap(runs, 'ER, M = 100').axes[0].get_images()[0]
    np.testing.assert_allclose(image.get_array()[0], [85.5, 41.0, 30.5])  # first rows .85 .40 .30 / .86 .42 .31


def test_variant_names_the_ablation_row_and_source_only_without_memory():
    names = {plots.variant(r) for r in load_records([RUNS / 'table3'])}
    assert names == {'oclplace_m500_a', 'oclplace_m500'}
    assert {plots.variant(r) for r in load_records([RUNS]) if r['method'] == 'source_only'} == {'source_only'}


def test_main_writes_png_and_pdf(tmp_path):
    assert plots.main(['fig3', str(RUNS), '--memory-size', '200', '--out', str(tmp_path)]) == 0
    assert plots.main(['heatmaps', str(RUNS / 'table3'), '--out', str(tmp_path)]) == 0
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == ['fig3_synthetic_m200.pdf', 'fig3_synthetic_m200.png',
                       'heatmap_synthetic_oclplace_m500.pdf', 'heatmap_synthetic_oclplace_m500.png',
                       'heatmap_synthetic_oclplace_m500_a.pdf', 'heatmap_synthetic_oclplace_m500_a.png']
    assert (tmp_path / 'fig3_synthetic_m200.png').read_bytes()[:4] == b'\x89PNG'
    assert (tmp_path / 'fig3_synthetic_m200.pdf').read_bytes()[:4] == b'%PDF'


class TinyAerialSequence:
    """Three downward-looking scans over flat ground with one 10 m block, 1 m apart along x."""
    name = 'tiny'

    def __init__(self):
        self.times = np.arange(3.0)
        self.poses = np.tile(np.eye(4), (3, 1, 1))
        self.poses[:, 0, 3] = np.arange(3.0)
        g = np.stack(np.meshgrid(np.arange(-20.0, 20.0, 0.5), np.arange(-20.0, 20.0, 0.5)), -1).reshape(-1, 2)
        z = np.where((np.abs(g[:, 0]) < 5) & (np.abs(g[:, 1]) < 5), 10.0, 0.0) - 30.0  # sensor 30 m up
        self.world = np.column_stack([g, z])

    def __len__(self):
        return 3

    def points(self, i):
        return (self.world - self.poses[i, :3, 3]).astype(np.float32)  # identity rotation


def test_fig2_images_density_over_height_of_the_same_scans():
    bev = {'range_m': 20.0, 'voxel_m': 1.0, 'pixel_m': 1.0, 'z_range_m': 50.0, 'density_cap': 10,
           'height_clip_m': 20.0, 'aggregate': 2}
    density, height = plots.bev_pairs(TinyAerialSequence(), [1, 2], bev)
    assert density.shape == height.shape == (2, 41, 41) and density.dtype == np.uint8
    # Height: the block (10 m above the ground) is the tallest mean, so it maps to 255 and the ground to 0.
    assert height[0, 20, 20] == 255 and height[0, 20, 35] == 0
    # Density cannot tell the block from the ground: both are one flat layer of points.
    assert density[0, 20, 20] == density[0, 20, 35] > 0
    fig = plots.fig2(density, height, [1, 2], 'tiny', bev)
    panels, bars = fig.axes[:4], fig.axes[4:]
    assert [ax.get_title().split('\n')[0] for ax in panels] == ['density, scan 1', 'density, scan 2',
                                                                 'height, scan 1', 'height, scan 2']
    np.testing.assert_array_equal(panels[3].get_images()[0].get_array(), height[1] / 255.0)
    # A paper figure's labels: metres around the sensor, a labelled colour bar per row, the saturation said.
    assert panels[0].get_images()[0].get_extent() == [20.0, -20.0, -20.0, 20.0]
    assert panels[2].get_ylabel() == 'x, forward (m)' and panels[3].get_xlabel() == 'y, left (m)'
    assert [b.get_ylabel() for b in bars] == ['point count / image max\n(count capped at 10)',
                                              'height / h_max\n(h_max <= 20 m)']
    assert panels[0].get_title().endswith('% of occupied pixels at max')


def test_fig2_on_the_synthetic_world(tmp_path):
    pytest.importorskip('datasets.synthetic', reason='datasets.synthetic is not written yet')
    from datasets import synthetic
    if not hasattr(synthetic, 'generate_world'):
        pytest.skip('datasets.synthetic.generate_world is not written yet')
    args = ['configs/cpu.yaml', f'cache_dir={tmp_path / "cache"}', 'synthetic.world.length_scale=0.025',
            'progress=false']
    assert plots.main(['fig2', *args, '--frames', '2', '--out', str(tmp_path)]) == 0
    assert (tmp_path / 'fig2_synthetic.png').is_file() and (tmp_path / 'fig2_synthetic.pdf').is_file()


@pytest.mark.parametrize('figure', ['fig3', 'heatmaps'])
def test_missing_or_empty_run_folder_is_named(tmp_path, figure):
    with pytest.raises(plots.PlotError, match=f'run folder not found: {tmp_path / "nope"}'):
        plots.main([figure, str(tmp_path / 'nope'), '--out', str(tmp_path)])
    with pytest.raises(plots.PlotError, match=f'no finished runs .* under {tmp_path}'):
        plots.main([figure, str(tmp_path), '--out', str(tmp_path / 'figures')])
    (tmp_path / 'a.png').write_bytes(b'x')
    with pytest.raises(plots.PlotError, match=r'--out .*a\.png: is a file; give the folder the figures go to'):
        plots.main([figure, str(tmp_path), '--out', str(tmp_path / 'a.png')])


DEMO = Path(__file__).parent / 'fixtures' / 'demo_runs'  # 4 finished runs (seed 0, M = 500) of the first protocol


def test_fig3_of_the_demo_draws_all_four_methods_without_zero_width_errors():
    top, bottom = plots.fig3(load_records([DEMO]), memory_size=500).axes
    assert [line.get_label() for line in top.get_lines()] == ['Source-only', 'Fine-tuning', 'ER', 'OCLPlace']
    assert len(top.collections) == 0  # no std band from one seed
    assert all(c.errorbar is None for c in bottom.containers) and len(bottom.patches) == 4 * 6
    assert top.get_title().endswith('(M = 500; 1 seed)') and bottom.get_title().endswith('(1 seed)')


def test_heatmap_names_method_and_seeds_and_labels_its_colour_bar():
    runs = load_records([DEMO / 'oclplace'])
    fig = plots.heatmap(runs, plots.display_name(runs[0]))
    ax, bar = fig.axes
    assert ax.get_title() == 'OCLPlace, M = 500: max F1 (%), 1 seed' and bar.get_ylabel() == 'max F1 (%)'
    assert not any('±' in t.get_text() for t in ax.texts)
    two = [r for r in load_records([RUNS]) if plots.variant(r) == 'er_m100']
    assert plots.heatmap(two, 'x').axes[0].get_title() == 'x: max F1 (%), mean ± std over 2 seeds'


def test_display_names_are_the_papers():
    names = sorted({plots.display_name(r) for r in load_records([RUNS])})
    assert names == ['ER, M = 100', 'ER, M = 200', 'Fine-tuning, M = 100', 'Fine-tuning, M = 200',
                     'OCLPlace [a] (Table III), M = 500',
                     'OCLPlace, M = 100', 'OCLPlace, M = 200', 'OCLPlace, M = 500', 'Source-only']
