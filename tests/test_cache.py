"""BEV cache: built once, read back identically, keyed by every image-changing setting, causal subsampling."""
import json
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from datasets.base import DatasetError
from datasets.cache import load_or_build, subsample_by_distance
from models.bev import density_image


class ToySequence:
    """A LidarSequence of random scans moving 1 m per frame along x; scan 2 is empty."""
    name = 'toy/00'

    def __init__(self, n=6):
        rng = np.random.default_rng(0)
        self.scans = [rng.uniform(-30, 30, (500, 4)).astype(np.float32) for _ in range(n)]
        self.scans[2] = np.zeros((0, 4), np.float32)
        self.poses = np.tile(np.eye(4), (n, 1, 1))
        self.poses[:, 0, 3] = np.arange(n)
        self.times = np.arange(n) * 0.1
        self.reads = 0

    def __len__(self):
        return len(self.times)

    def points(self, i):
        self.reads += 1
        return self.scans[i]


BEV = {'kind': 'density', 'range_m': 40.0, 'z_range_m': 40.0, 'voxel_m': 0.4, 'pixel_m': 1.25,
       'density_cap': 10, 'height_clip_m': 20.0, 'aggregate': 1, 'subsample_m': 0.0}


def test_build_then_reuse(tmp_path):
    seq = ToySequence()
    a = load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    reads = seq.reads
    b = load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    assert seq.reads == reads  # second call read no scan
    assert len(a) == 5  # the empty scan is skipped ...
    meta = json.loads(next(tmp_path.glob('bev/*/meta.json')).read_text())
    assert meta['skipped_empty'] == 1 and meta['skipped'] == {'empty_bev': 1}  # ... and counted
    assert np.array_equal(a.images, b.images) and np.array_equal(a.positions[:, 0], [0, 1, 3, 4, 5])
    assert np.array_equal(a.images[0], density_image(seq.scans[0][:, :3], range_m=40.0, voxel_m=0.4,
                                                     pixel_m=1.25, cap=10, z_range_m=40.0))
    assert a.images.shape[1:] == (65, 65)


def test_changed_setting_rebuilds(tmp_path):
    seq = ToySequence()
    load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    c = load_or_build(seq, {'loader': 'toy'}, {**BEV, 'pixel_m': 2.5}, tmp_path, progress=False)
    assert c.images.shape[1:] == (33, 33) and len(list(tmp_path.glob('bev/*/meta.json'))) == 2
    assert not list(tmp_path.glob('bev/.tmp-*'))  # no half-written entry left behind


def test_subsample_by_distance_is_causal():
    p = np.array([[0, 0, 0], [0.4, 0, 0], [1.1, 0, 0], [1.5, 0, 0], [2.2, 0, 0]], float)
    assert subsample_by_distance(p, 1.0).tolist() == [0, 2, 4]
    assert subsample_by_distance(p, 0.0).tolist() == [0, 1, 2, 3, 4]


def test_concurrent_runs_build_an_entry_once(tmp_path, monkeypatch):
    # Two runs that need the same missing entry at once: the second waits on the lock, then reads the first's.
    import datasets.cache as cache
    builds, build = [], cache._build

    def slow_build(*args, **kw):
        builds.append(1)
        time.sleep(0.3)  # both runs are inside load_or_build now
        build(*args, **kw)

    monkeypatch.setattr(cache, '_build', slow_build)
    with ThreadPoolExecutor(2) as pool:
        a, b = pool.map(lambda _: load_or_build(ToySequence(), {'loader': 'toy'}, BEV, tmp_path, progress=False),
                        range(2))
    assert len(builds) == 1 and np.array_equal(a.images, b.images) and len(a) == 5


def test_every_skip_is_counted_in_meta_and_printed(tmp_path, capsys):
    from datasets.nclt import NcltSequence
    from tests.test_datasets_nclt import DATE, make_nclt
    make_nclt(tmp_path / 'nclt')  # 6 scans, 3 outside the ground-truth span; a NaN ground-truth row
    seq = NcltSequence(tmp_path / 'nclt', DATE)
    load_or_build(seq, {'loader': 'nclt'}, BEV, tmp_path / 'cache', progress=False, max_skip_share=0.5)
    meta = json.loads(next((tmp_path / 'cache').glob('bev/*/meta.json')).read_text())
    assert (meta['frames'], meta['source_scans']) == (3, 6)
    assert meta['skipped'] == {'outside_gt': 3} and meta['skipped_rows'] == {'nonfinite_gt_rows': 1}
    assert capsys.readouterr().out == (f'BEV nclt/{DATE}: 3 frames of 6 scans; skipped 3 scans (outside_gt 3), '
                                       'ground-truth rows nonfinite_gt_rows 1\n')


def test_ground_truth_covering_half_the_scans_is_an_error(tmp_path):
    from datasets.nclt import NcltSequence
    from tests.test_datasets_nclt import DATE, make_nclt
    make_nclt(tmp_path / 'nclt')
    seq = NcltSequence(tmp_path / 'nclt', DATE)
    with pytest.raises(DatasetError, match=rf'nclt/{DATE}: skipped 3 of 6 scans \(outside_gt 3\), 50 % > the 20 %'):
        load_or_build(seq, {'loader': 'nclt'}, BEV, tmp_path / 'cache', progress=False)
    assert not list((tmp_path / 'cache').glob('bev/*/meta.json'))  # nothing cached


def test_nonfinite_points_are_counted_once_per_scan_and_limited(tmp_path):
    seq = ToySequence()
    seq.dropped_nonfinite = {}
    points = seq.points

    def points_dropping_one(i):  # like the loaders: scan i had one NaN point, dropped when read
        seq.dropped_nonfinite[i] = 1
        return points(i)

    seq.points = points_dropping_one
    load_or_build(seq, {'loader': 'toy'}, {**BEV, 'aggregate': 3}, tmp_path, progress=False)
    meta = json.loads(next(tmp_path.glob('bev/*/meta.json')).read_text())
    assert (meta['nonfinite_points'], meta['points_read']) == (6, 5 * 500 + 6)  # scans read 3 times count once
    assert meta['skipped'] == {}  # aggregation fills the empty scan 2
    seq.dropped_nonfinite = {i: 1000 for i in range(6)}
    seq.points = points
    with pytest.raises(DatasetError, match='toy/00: 6000 of 8500 points read are non-finite'):
        load_or_build(seq, {'loader': 'toy2'}, BEV, tmp_path, progress=False)


def test_a_damaged_or_incomplete_entry_is_named_or_rebuilt_and_a_killed_builds_files_go(tmp_path):
    seq = ToySequence()
    good = load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    (entry,) = tmp_path.glob('bev/toy_00-*')
    (entry / 'source_index.npy').unlink()  # an entry from before source_index.npy: built again, not a crash
    killed = tmp_path / 'bev' / f'.tmp-{entry.name}-x1y2'  # a build of this entry killed half-way
    killed.mkdir()
    (killed / 'images.npy').write_bytes(b'partial')
    again = load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    assert np.array_equal(again.images, good.images) and (entry / 'source_index.npy').is_file()
    assert not killed.exists() and not list(tmp_path.glob('bev/.tmp-*')) and not list(entry.glob('.*.tmp'))
    reads = seq.reads
    images = (entry / 'images.npy').read_bytes()
    (entry / 'images.npy').write_bytes(images[:len(images) // 2])  # a crash of the machine mid-write
    with pytest.raises(DatasetError, match=rf'{entry}: damaged BEV cache entry \(ValueError: .*\); delete the '
                                           'folder and the next run rebuilds it'):
        load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    (entry / 'images.npy').write_bytes(images)
    (entry / 'meta.json').write_text('')
    with pytest.raises(DatasetError, match=rf'{entry}: damaged BEV cache entry \(JSONDecodeError'):
        load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    assert seq.reads == reads  # named, never silently rebuilt over


def test_a_reused_entry_is_held_to_the_max_skip_share_of_the_run_that_uses_it(tmp_path):
    seq = ToySequence()  # 1 of 6 scans (17 %) gives an empty image
    load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False, max_skip_share=0.5)
    with pytest.raises(DatasetError, match=r'toy/00: skipped 1 of 6 scans \(empty_bev 1\), 17 % > the 10 %'):
        load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False, max_skip_share=0.1)


def test_scan_context_cache_drops_a_killed_builds_file_and_names_a_damaged_one(tmp_path):
    from datasets.cache import load_or_build_scan_context
    seq = ToySequence()
    frames = load_or_build(seq, {'loader': 'toy'}, BEV, tmp_path, progress=False)
    settings = {'rings': 4, 'sectors': 8, 'max_range_m': 40.0}
    load_or_build_scan_context(seq, frames, {'loader': 'toy'}, settings, 1, tmp_path, progress=False)
    (path,) = (tmp_path / 'scan_context').glob('*.npy')
    path.unlink()
    killed = path.with_name(f'.{path.name}.999999999.x1y2.tmp')  # a build of this file killed mid-write
    other = path.with_name(f'.other-entry.npy.{os.getpid()}.x1y2.tmp')  # another entry's, being written now
    killed.write_bytes(b'partial')
    other.write_bytes(b'partial')
    a = load_or_build_scan_context(seq, frames, {'loader': 'toy'}, settings, 1, tmp_path, progress=False)
    assert a.descriptors.shape == (5, 4, 8) and not killed.exists() and other.exists()
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetError, match=rf'{path}: damaged Scan Context cache file \(ValueError'):
        load_or_build_scan_context(seq, frames, {'loader': 'toy'}, settings, 1, tmp_path, progress=False)
