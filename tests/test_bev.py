"""BEV density / height images (paper Eq. 3-6, BEVPlace++ geometry) against hand-computed pixels and, on random
scans, against the reference implementation of tests/reference_bev.py."""
import numpy as np
import pytest
import torch

from models.bev import bev_image, density_image, height_image, to_network_input, voxel_centroids
from tests.reference_bev import reference_bev


def stack(x, y, n, z0=0.0):
    """n points above (x, y), 1 m apart in z: n distinct voxels, one pixel. Stacks in neighbouring pixels
    can share x/y voxels, so each gets its own z0."""
    return [(x, y, z0 + k) for k in range(n)]


def test_density_hand_placed_pixels_cap_and_rounding():
    pts = np.array(stack(0.1, 0.1, 12)          # row 100, col 100; 12 voxels -> capped at 10 -> 255
                   + stack(-0.1, 0.1, 1, 15.5)  # row 101 (floor(-0.25) = -1), col 100; 255/10 = 25.5 -> 26
                   + stack(0.1, -0.1, 3, 30.5)  # row 100, col 101; 76.5 -> 76
                   + stack(39.9, -39.9, 5)      # row 1, col 200; 127.5 -> 128
                   + stack(-39.9, 39.9, 10)     # row 200, col 1; 255
                   + [(40.0, 0.0, 0.0), (-40.0, 5.0, 0.0), (0.0, 40.0, 0.0), (5.0, 5.0, 40.0)],  # cropped
                   np.float32)
    img = density_image(pts)
    assert img.shape == (201, 201) and img.dtype == np.uint8
    expected = np.zeros((201, 201), np.uint8)
    expected[100, 100], expected[101, 100], expected[100, 101] = 255, 26, 76
    expected[1, 200], expected[200, 1] = 128, 255
    np.testing.assert_array_equal(img, expected)


def test_density_crop_is_strict_and_z_range_widens_it():
    # Without the crop, x = 40 would land in row 0 (100 - floor(100)) and z = 45 would add a voxel.
    pts = np.array(stack(0.1, 0.1, 2) + [(40.0, 0.1, 0.0), (0.1, 0.1, 45.0)], np.float64)
    img = density_image(pts)
    assert img[100, 100] == 255 and np.count_nonzero(img) == 1
    wide = density_image(pts, z_range_m=50.)
    assert wide[100, 100] == 255 and np.count_nonzero(wide) == 1
    # 3 centroids now: with 2 the pixel would still be the max; compare against a lone pixel instead.
    pts2 = np.vstack([pts, [[-20.1, 0.1, 0.0]]])
    assert density_image(pts2)[151, 100] == 128            # 1 of 2 -> 127.5 -> 128
    assert density_image(pts2, z_range_m=50.)[151, 100] == 85  # 1 of 3 -> 85


def test_crop_compares_float32_points_in_float64():
    edge = np.float32(40.1)  # 40.09999847 < 40.1, although float32(40.1) == edge
    img = density_image(np.array([(edge, 0.0, 0.0)], np.float32), range_m=40.1, pixel_m=0.1)
    assert img.shape == (803, 803) and img[1, 401] == 255


def test_row0_col0_stay_empty(rng=np.random.default_rng(3)):
    pts = rng.uniform(-40, 40, (20000, 3))
    pts[:100, :2] = np.nextafter(40.0, 0.0)  # closest representable points to the crop edge
    img = density_image(pts)
    assert img[0].max() == 0 and img[:, 0].max() == 0
    assert img[1].max() > 0 and img[:, 1].max() > 0 and img[200].max() > 0 and img[:, 200].max() > 0


def test_height_hand_placed_pixels():
    pts = np.array([(5.1, 5.1, -2.0),                 # lowest point: height 0 (pixel 88, 88 -> value 0)
                    (0.1, 0.1, 3.0),                  # h = 5 = H_max -> 255
                    (0.1, -0.1, -1.0), (0.1, -0.1, 1.0),  # two voxels, h = 1 and 3 -> mean 2 -> 102
                    (-0.1, 0.1, -0.75)],              # h = 1.25 -> 63.75 -> 64
                   np.float32)
    img = height_image(pts)
    expected = np.zeros((201, 201), np.uint8)
    expected[100, 100], expected[100, 101], expected[101, 100] = 255, 102, 64
    np.testing.assert_array_equal(img, expected)


def test_height_clip_at_20_m():
    pts = np.array([(5.1, 5.1, 0.0), (0.1, 0.1, 32.0), (0.1, -0.1, 10.0)], np.float64)
    img = height_image(pts)
    assert img[100, 100] == 255   # 32 m clipped to H_max = 20 m
    assert img[100, 101] == 128   # 10 / 20 * 255 = 127.5 -> 128
    assert np.count_nonzero(img) == 2
    assert height_image(pts, height_clip_m=40.)[100, 101] == 80  # H_max = 32: 79.69 -> 80


def test_height_flat_and_empty_scans_are_zero():
    assert height_image(np.array([(1.0, 1.0, 0.5), (3.0, 1.0, 0.5)])).max() == 0
    assert height_image(np.zeros((0, 3))).max() == 0
    assert density_image(np.array([(50.0, 0.0, 0.0)])).max() == 0


def test_voxel_centroid_is_mean_of_points_in_voxel():
    pts = np.array([(0.0, 0.0, 0.0), (0.1, 0.1, 0.1), (5.0, 5.0, 5.0)])
    # anchor = -0.2: the first two points are both in voxel (0, 0, 0), the third alone.
    np.testing.assert_allclose(voxel_centroids(pts, 0.4), [(0.05, 0.05, 0.05), (5.0, 5.0, 5.0)], atol=1e-15)


def test_voxel_grid_is_anchored_per_scan():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 4, (400, 3))
    base = voxel_centroids(pts, 0.4)
    for shift in (0.17, -3.33, 12.05):
        moved = voxel_centroids(pts + shift, 0.4)
        assert moved.shape == base.shape
        np.testing.assert_allclose(moved, base + shift, atol=1e-9)
    # A world-fixed grid would regroup the shifted points: the two scans share no voxel partition.
    fixed = lambda p: len(np.unique(np.floor(p / 0.4), axis=0))  # noqa: E731
    assert fixed(pts) != fixed(pts + 0.17)


def random_scan(rng, n):
    """Mix of continuous points, points on the 0.2 m lattice (voxel and pixel boundaries), duplicates,
    points on and beyond the crop edges."""
    cont = rng.uniform(-45, 45, (n, 3)) * [1, 1, 0.2]
    lattice = rng.integers(-200, 201, (n // 2, 3)) * 0.2 * [1, 1, 0.1]
    edge = rng.choice([-40.0, 40.0, np.nextafter(40.0, 0), -np.nextafter(40.0, 0)], (50, 3))
    pts = np.vstack([cont, lattice, lattice[:100], edge])
    return pts[rng.permutation(len(pts))]


@pytest.mark.parametrize('seed', [0, 1, 2])
@pytest.mark.parametrize('dtype', [np.float32, np.float64])
def test_fast_equals_reference_on_random_scans(seed, dtype):
    rng = np.random.default_rng(seed)
    pts = random_scan(rng, 2000).astype(dtype)
    for kind in ('density', 'height'):
        np.testing.assert_array_equal(bev_image(pts, kind), reference_bev(pts, kind), err_msg=kind)
    coarse = dict(range_m=40., voxel_m=1.0, pixel_m=1.25)  # CPU preset: 65 x 65, voxels != pixels
    np.testing.assert_array_equal(density_image(pts, **coarse), reference_bev(pts, 'density', **coarse))


def test_tall_crop_uses_sorting_path_with_same_result():
    # 201 x 201 x 12501 cells exceeds the dense-grid limit, so the np.unique grouping runs.
    rng = np.random.default_rng(4)
    pts = random_scan(rng, 1500)
    pts[:300, 2] = rng.uniform(0, 4999, 300)
    for kind in ('density', 'height'):
        np.testing.assert_array_equal(bev_image(pts, kind, z_range_m=5000.),
                                      reference_bev(pts, kind, z_range_m=5000.), err_msg=kind)


def test_bad_arguments_raise():
    with pytest.raises(ValueError, match='points'):
        density_image(np.zeros((4, 2)))
    with pytest.raises(ValueError, match='range_m / pixel_m'):
        density_image(np.zeros((4, 3)), pixel_m=0.3)
    with pytest.raises(ValueError, match='unknown BEV kind'):
        bev_image(np.zeros((4, 3)), kind='intensity')
    with pytest.raises(ValueError, match='finite'):
        voxel_centroids(np.array([(0.0, np.nan, 0.0)]), 0.4)


def test_to_network_input():
    img = np.array([[[0, 128], [255, 64]]], np.uint8)
    x = to_network_input(img)
    assert x.shape == (1, 3, 2, 2) and x.dtype == torch.float32
    torch.testing.assert_close(x[0, 2], torch.tensor([[0.0, 0.5], [255 / 256, 0.25]]))
    torch.testing.assert_close(to_network_input(torch.from_numpy(img)), x)
    with pytest.raises(ValueError, match='uint8'):
        to_network_input(img.astype(np.float32))
