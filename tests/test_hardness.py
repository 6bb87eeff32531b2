"""Hardness (Eq. 8-12), forgetting (Algorithm 1) and the PCA projection (Eq. 7)."""
import numpy as np
import pytest

from memory.hardness import forgetting_step, hardness, pair_hardness, pca_project, position_sq_dists

# Six items, three pairs (0,1) (2,3) (4,5). Pairs 0 and 1 lie on one x axis of environment 0; pair 2 is in
# environment 1, whose coordinates happen to overlap but are another frame. tau_neg = 10 m.
POSITIONS = np.array([[0, 0, 0], [2, 0, 0], [8, 0, 0], [11, 0, 0], [0, 0, 0], [3, 0, 0]], dtype=np.float64)
ENV = np.array([0, 0, 0, 0, 1, 1])
Z = np.array([[0, 0], [1, 0], [0, 1], [3, 0], [0, 2], [2, 3]], dtype=np.float64)
MARGIN, TAU_NEG, TAU_HARD = 0.5, 10.0, 2.0
# D_p (m^2): 0-2 64, 1-2 36, 1-3 81 are within tau_neg^2 = 100 (masked); 0-3 is 121 (valid); env 0 vs 1: inf.
# Valid negatives: 0 {3,4,5}, 1 {4,5}, 2 {4,5}, 3 {0,4,5}, 4 {0,1,2,3}, 5 {0,1,2,3}.
# D_f: 0-1 1, 0-3 9, 0-4 4, 0-5 13 | 1-4 5, 1-5 10 | 2-3 10, 2-4 1, 2-5 8 | 3-0 9, 3-4 13, 3-5 10 |
#      4-5 5, 4-0 4, 4-1 5, 4-2 1, 4-3 13 | 5-0 13, 5-1 10, 5-2 8, 5-3 10.
# h = margin + d_pos - min over valid negatives:
EXPECTED_H = np.array([0.5 + 1 - 4, 0.5 + 1 - 5, 0.5 + 10 - 1, 0.5 + 10 - 9, 0.5 + 5 - 1, 0.5 + 5 - 8])
EXPECTED_HARDEST = np.array([4, 4, 4, 0, 2, 2])


def test_hand_computed_hardness_and_hardest_negatives():
    h, hardest = hardness(Z, POSITIONS, ENV, MARGIN, TAU_NEG)
    np.testing.assert_allclose(h, EXPECTED_H)  # [-2.5, -3.5, 9.5, 1.5, 4.5, -2.5]
    np.testing.assert_array_equal(hardest, EXPECTED_HARDEST)
    np.testing.assert_allclose(pair_hardness(h), [-2.5, 9.5, 4.5])


def test_environments_are_separate_frames():
    # Ignoring env would put item 4 on top of item 0 and mask it; with env it stays a valid negative.
    h_same_env, _ = hardness(Z, POSITIONS, np.zeros(6, dtype=int), MARGIN, TAU_NEG)
    assert h_same_env[4] == pytest.approx(0.5 + 5 - 13)  # only item 3 would remain a negative
    d = position_sq_dists(POSITIONS, ENV, POSITIONS, ENV)
    assert np.isinf(d[0, 4]) and d[0, 1] == 4.0 and d[4, 5] == 9.0


def test_partner_is_never_a_negative_even_beyond_tau_neg():
    # tau_neg = 1.5 m < the 2 m between items 0 and 1: item 1's closest feature (partner 0, D_f 1) is
    # spatially a negative, but Eq. 11 compares against the partner, so the hardest is item 2 (D_f 2).
    h, hardest = hardness(Z, POSITIONS, ENV, MARGIN, 1.5)
    assert hardest[1] == 2 and h[1] == pytest.approx(0.5 + 1 - 2)


def test_forgetting_step_prunes_easy_pairs_and_collects_hard_triplets():
    # D' = 2 = D: the PCA is an exact rotation, so every distance and score is unchanged.
    out = forgetting_step(Z.astype(np.float32), POSITIONS, ENV, np.random.default_rng(0), margin=MARGIN,
                          tau_neg_m=TAU_NEG, tau_hard=TAU_HARD, pca_dim=2)
    np.testing.assert_allclose(out.item_hardness, EXPECTED_H, atol=1e-5)
    np.testing.assert_array_equal(out.prune_pairs, [0])  # pair hardness -2.5 <= 0
    np.testing.assert_array_equal(out.anchors, [2, 4])  # 9.5 and 4.5 > tau_hard; item 3 (1.5) is not
    np.testing.assert_array_equal(out.positives, [3, 5])
    np.testing.assert_array_equal(out.negatives, [4, 2])
    np.testing.assert_allclose(out.triplet_hardness, [9.5, 4.5], atol=1e-5)


def test_pair_without_valid_negatives_is_kept_and_produces_no_nan():
    # One pair only: the partner is never a negative, so nothing can be judged.
    h, hardest = hardness(Z[:2], POSITIONS[:2], ENV[:2], MARGIN, TAU_NEG)
    assert np.all(h == -np.inf) and np.all(hardest == -1)
    # Every item within tau_neg of every other: same outcome for all three pairs.
    out = forgetting_step(Z.astype(np.float32), np.zeros((6, 3)), np.zeros(6, dtype=int),
                          np.random.default_rng(0), margin=MARGIN, tau_neg_m=TAU_NEG, tau_hard=TAU_HARD,
                          pca_dim=2)
    assert out.prune_pairs.size == 0 and out.anchors.size == 0
    assert not np.isnan(out.item_hardness).any()


def test_identical_descriptors_give_margin_hardness_without_nan():
    # A random row repeated: its float32 mean is off by rounding, so the centred rows are ~1e-7, not 0.
    desc = np.tile(np.random.default_rng(0).standard_normal(16).astype(np.float32), (6, 1))
    out = forgetting_step(desc, POSITIONS, ENV, np.random.default_rng(0), margin=MARGIN, tau_neg_m=TAU_NEG,
                          tau_hard=TAU_HARD, pca_dim=4)
    np.testing.assert_allclose(out.item_hardness, MARGIN)  # all distances are 0
    assert out.prune_pairs.size == 0


def test_hardness_rejects_an_odd_item_count():
    with pytest.raises(ValueError, match="even"):
        hardness(Z[:5], POSITIONS[:5], ENV[:5], MARGIN, TAU_NEG)


def sq_dists(x: np.ndarray) -> np.ndarray:
    x = x.astype(np.float64)
    return ((x[:, None] - x[None]) ** 2).sum(-1)


def test_pca_preserves_distances_when_d_out_covers_the_rank():
    rng = np.random.default_rng(0)
    z = (rng.standard_normal((20, 5)) @ rng.standard_normal((5, 50)) + 3.0).astype(np.float32)  # rank 5
    y = pca_project(z, 64, rng)
    assert y.shape == (20, 5)
    np.testing.assert_allclose(sq_dists(y), sq_dists(z), rtol=1e-4, atol=1e-3)


def test_pca_matches_the_exact_principal_components():
    rng = np.random.default_rng(1)
    z = (rng.standard_normal((30, 8)) * np.arange(8, 0, -1)).astype(np.float32)
    zc = z.astype(np.float64) - z.mean(axis=0)
    _, vec = np.linalg.eigh(zc.T @ zc)
    exact = zc @ vec[:, ::-1][:, :3]
    y = pca_project(z, 3, rng)
    np.testing.assert_allclose(np.abs(y), np.abs(exact), atol=1e-4)  # columns agree up to sign


def test_randomized_pca_captures_the_top_subspace_of_a_large_matrix():
    # l = 26 probes < min(n, D): the randomized path. Rank-20 signal plus small noise.
    rng = np.random.default_rng(2)
    signal = rng.standard_normal((300, 20)) @ rng.standard_normal((20, 2000))
    z = (signal + 0.01 * rng.standard_normal((300, 2000))).astype(np.float32)
    y = pca_project(z, 16, np.random.default_rng(3))
    zc = z.astype(np.float64) - z.mean(axis=0)
    top_variance = np.linalg.eigvalsh(zc @ zc.T)[-16:].sum()  # exact: sum of the 16 largest S^2
    captured = (y.astype(np.float64) ** 2).sum() / top_variance
    assert y.shape == (300, 16) and 0.999 < captured <= 1.0 + 1e-6


def test_pca_degenerate_inputs():
    rng = np.random.default_rng(0)
    assert pca_project(rng.standard_normal((4, 100)), 64, rng).shape == (4, 3)  # n < d_out: rank n - 1
    repeated = np.tile(rng.standard_normal(100).astype(np.float32), (100, 1))
    assert pca_project(repeated, 8, rng).shape == (100, 0)  # identical descriptors (rounding noise only)
    assert pca_project(np.ones((1, 100)), 8, rng).shape == (1, 0)
    assert pca_project(np.zeros((0, 100)), 8, rng).shape == (0, 0)
    with pytest.raises(ValueError, match="d_out"):
        pca_project(np.ones((5, 10)), 0, rng)


def test_pca_is_deterministic_given_the_generator():
    z = np.random.default_rng(0).standard_normal((50, 300)).astype(np.float32)
    np.testing.assert_array_equal(pca_project(z, 8, np.random.default_rng(7)),
                                  pca_project(z, 8, np.random.default_rng(7)))
