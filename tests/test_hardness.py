"""Hardness (Eq. 8-12), forgetting (Algorithm 1) and the PCA projection (Eq. 7)."""
import numpy as np
import pytest

from memory.hardness import (forgetting_step, hardness, pair_hardness, pca_project, position_sq_dists,
                             triplet_hardness)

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


def test_forgetting_step_prunes_easy_pairs_and_scores_the_candidate_triplets():
    # D' = 2 = D: the PCA is an exact rotation, so every distance and score is unchanged.
    out = forgetting_step(Z.astype(np.float32), POSITIONS, ENV, margin=MARGIN, tau_neg_m=TAU_NEG, pca_dim=2)
    np.testing.assert_allclose(out.item_hardness, EXPECTED_H, atol=1e-5)
    np.testing.assert_array_equal(out.hardest, EXPECTED_HARDEST)
    np.testing.assert_array_equal(out.prune_pairs, [0])  # pair hardness -2.5 <= 0
    hard = np.flatnonzero(out.item_hardness > TAU_HARD)  # Alg. 1 line 13, selected by the caller
    np.testing.assert_array_equal(hard, [2, 4])  # 9.5 and 4.5 > tau_hard; item 3 (1.5) is not


def test_triplet_hardness_is_the_score_of_eq_11_for_one_negative():
    a, p, n = np.array([[0.0, 0.0]]), np.array([[1.0, 0.0]]), np.array([[0.0, 2.0]])
    np.testing.assert_allclose(triplet_hardness(a, p, n, 0.5), [0.5 + 1 - 4])
    # hardness() scores item i as the triplet (i, i ^ 1, hardest[i]) with the same function
    h, hardest = hardness(Z, POSITIONS, ENV, MARGIN, TAU_NEG)
    items = np.arange(6)
    np.testing.assert_allclose(h, triplet_hardness(Z, Z[items ^ 1], Z[hardest], MARGIN))


def test_pairs_without_valid_negatives_are_pruned_as_alg_1_line_12_reads():
    # One pair only: the partner is never a negative, so no item has a negative: h = -inf, no NaN.
    h, hardest = hardness(Z[:2], POSITIONS[:2], ENV[:2], MARGIN, TAU_NEG)
    assert np.all(h == -np.inf) and np.all(hardest == -1)
    # Every item within tau_neg of every other: no pair can form a triplet, and every pair is pruned.
    out = forgetting_step(Z.astype(np.float32), np.zeros((6, 3)), np.zeros(6, dtype=int), margin=MARGIN,
                          tau_neg_m=TAU_NEG, pca_dim=2)
    np.testing.assert_array_equal(out.prune_pairs, [0, 1, 2])
    assert not np.isnan(out.item_hardness).any() and np.all(out.hardest == -1)
    # A pair with one judged item is judged by that item alone: pair (2, 3) of the example keeps h_2 = 9.5.
    assert pair_hardness(np.array([-np.inf, -np.inf, 9.5, -np.inf])).tolist() == [-np.inf, 9.5]


def test_identical_descriptors_give_margin_hardness_without_nan():
    # A random row repeated: its float32 mean is off by rounding, so the centred rows are ~1e-7, not 0.
    desc = np.tile(np.random.default_rng(0).standard_normal(16).astype(np.float32), (6, 1))
    out = forgetting_step(desc, POSITIONS, ENV, margin=MARGIN, tau_neg_m=TAU_NEG, pca_dim=4)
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
    y = pca_project(z, 64)
    assert y.shape == (20, 5)
    np.testing.assert_allclose(sq_dists(y), sq_dists(z), rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize('n, dim', [(30, 8), (8, 30)])  # covariance side (n > D), Gram side (n <= D)
def test_pca_matches_the_exact_principal_components(n, dim):
    rng = np.random.default_rng(1)
    z = (rng.standard_normal((n, dim)) * np.linspace(3, 1, dim)).astype(np.float32)
    zc = z.astype(np.float64) - z.mean(axis=0)
    _, _, vt = np.linalg.svd(zc, full_matrices=False)
    exact = zc @ vt[:3].T
    y = pca_project(z, 3)
    np.testing.assert_allclose(np.abs(y), np.abs(exact), atol=1e-4)  # columns agree up to sign


def test_forgetting_decisions_equal_those_of_an_exact_float64_pca_at_the_paper_size():
    # 2N = 500 items of D = 8192 (M = 500, the paper's descriptor), D' = 64, with the spectrum real
    # descriptors have around the cut: sigma_64 / sigma_65 = 1.009 (measured on KITTI BEVs). A randomized
    # PCA with one power iteration matched the exact pruning set in 5 of 12 such memories.
    rng = np.random.default_rng(0)
    n, dim, d_out = 500, 8192, 64
    sing = 1.0 / (1.0 + 0.009 * np.arange(n))  # consecutive ratios 1.009 (close to it near the cut)
    u = np.linalg.qr(rng.standard_normal((n, n)))[0]
    v = rng.standard_normal((dim, n)) / np.sqrt(dim)  # nearly orthonormal columns (a QR costs seconds)
    z = ((u * sing) @ v.T * 2.0).astype(np.float32)
    x = np.repeat(30.0 * np.arange(n // 2), 2) + np.tile([0.0, 2.0], n // 2)  # pairs 2 m apart, 30 m between
    positions, env = np.c_[x, np.zeros((n, 2))], np.zeros(n, dtype=int)
    zc = z.astype(np.float64) - z.astype(np.float64).mean(axis=0)
    eigval, eigvec = np.linalg.eigh(zc @ zc.T)  # reference: every eigenpair of the float64 Gram matrix
    s64 = np.sqrt(np.maximum(eigval[::-1], 0))
    ref = eigvec[:, ::-1][:, :d_out] * s64[:d_out]  # U S = Zc V
    h0, hardest_ref = hardness(ref, positions, env, 0.0, 10.0)
    margin = -float(np.median(pair_hardness(h0)))  # about half of the pairs are pruned
    h_ref = h0 + margin
    out = forgetting_step(z, positions, env, margin=margin, tau_neg_m=10.0, pca_dim=d_out)
    assert s64[d_out - 1] / s64[d_out] < 1.01  # the hard case: nearly equal singular values at the cut
    pruned_ref = np.flatnonzero(pair_hardness(h_ref) <= 0)
    assert 0.2 * n / 2 < len(pruned_ref) < 0.8 * n / 2  # the margin makes the decisions non-trivial
    np.testing.assert_array_equal(out.prune_pairs, pruned_ref)
    np.testing.assert_array_equal(out.hardest, hardest_ref)
    tau_hard = float(np.median(h_ref))
    np.testing.assert_array_equal(np.flatnonzero(out.item_hardness > tau_hard), np.flatnonzero(h_ref > tau_hard))


def test_pca_degenerate_inputs():
    rng = np.random.default_rng(0)
    assert pca_project(rng.standard_normal((4, 100)), 64).shape == (4, 3)  # n < d_out: rank n - 1
    repeated = np.tile(rng.standard_normal(100).astype(np.float32), (100, 1))
    assert pca_project(repeated, 8).shape == (100, 0)  # identical descriptors (rounding noise only)
    assert pca_project(np.ones((1, 100)), 8).shape == (1, 0)
    assert pca_project(np.zeros((0, 100)), 8).shape == (0, 0)
    with pytest.raises(ValueError, match="d_out"):
        pca_project(np.ones((5, 10)), 0)


def test_a_copy_of_a_frame_is_no_negative_where_another_copy_is_near():
    """The SLAM detector's loop pair (4, 5) holds the match, frame 1, placed at the query's drifted position
    (item 5, x = 30.5). With frame ids, neither frame 1 itself (item 1) nor its first-visit neighbour (item 0)
    takes that copy as its hardest negative, nor does the query take frame 1's first copy (item 1, a copy of
    its own positive); without them all three would (the nearest descriptors)."""
    x = np.array([0.0, 1.0, 2.0, 3.0, 30.0, 30.5, 60.0, 61.0])
    positions = np.stack([x, np.zeros(8), np.zeros(8)], axis=1)
    z = np.array([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0], [0.1, 0.9], [0.8, 0.2], [0.95, 0.05], [0.5, -0.5],
                  [0.6, -0.4]])
    env = np.zeros(8, dtype=int)
    _, blind = hardness(z, positions, env, 0.3, 10.0)
    assert (blind[0], blind[1], blind[4]) == (5, 5, 1)
    _, hardest = hardness(z, positions, env, 0.3, 10.0, np.array([0, 1, 2, 3, 4, 1, 6, 7]))
    assert (hardest[0], hardest[1], hardest[4]) == (4, 4, 0)  # the next nearest real negatives
    # frame ids that are all distinct change nothing
    np.testing.assert_array_equal(hardness(z, positions, env, 0.3, 10.0, np.arange(8))[1], blind)
