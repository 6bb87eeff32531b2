"""metrics.py on hand-computed toy cases (loop closure, Eq. 18-20; continual metrics, Eq. 21-22)."""
import json

import numpy as np
import pytest

import metrics
from metrics import LoopClosureOutcomes


def _line(values):
    """(N, 3) points on the x axis (metres) or (N, 2) descriptors on a line."""
    v = np.asarray(values, dtype=np.float64)
    return v, np.c_[v, np.zeros_like(v), np.zeros_like(v)]


def _toy():
    """7 frames, 1 s apart, exclusion 2.5 s: query i searches frames 0..i-3 (frames 0-2 are skipped).

    x (m):     0, 100, 200,   1, 300, 201,   99     -> revisits: 3 (near 0), 5 (near 2), 6 (near 1)
    desc:      0,  10,  20, 0.1, 0.2, -0.3, 10.4    -> top-1: 3->0 (0.1), 4->0 (0.2), 5->0 (0.3), 6->1 (0.4)
    outcomes:                TP    FP    FP    TP   (4 is not a revisit, 5 matches a place 201 m away)
    """
    _, pos = _line([0, 100, 200, 1, 300, 201, 99])
    d = np.array([0, 10, 20, 0.1, 0.2, -0.3, 10.4], dtype=np.float32)
    desc = np.c_[d, np.zeros_like(d)]
    return desc, pos, np.arange(7.0), 2.5


def _outcomes(dist, revisit, correct, wrong):
    return LoopClosureOutcomes(query=np.arange(len(dist)), dist=np.asarray(dist, dtype=np.float64),
                               revisit=np.asarray(revisit), correct=np.asarray(correct),
                               wrong=np.asarray(wrong), n_skipped=0)


# ==== search ====

def test_top1_on_toy_trajectory():
    desc, _, times, excl = _toy()
    idx, dist = metrics.top1_candidates(desc, times, excl)
    np.testing.assert_array_equal(idx, [-1, -1, -1, 0, 0, 0, 1])
    np.testing.assert_allclose(dist[3:], [0.1, 0.2, 0.3, 0.4], rtol=1e-6)
    assert np.all(np.isinf(dist[:3]))


@pytest.mark.parametrize("t1, expected", [(1.0, 0), (1.01, 0), (0.99, 1)])
def test_exclusion_window_is_strict(t1, expected):
    # Query 3 (t = 3 s, window 2 s) may only use frames with t < 1 s. Frame 1 is a perfect
    # descriptor match at the same place, so it wins exactly when it is searchable.
    times = np.array([0.0, t1, 2.0, 3.0])
    desc = np.array([[5, 0], [1, 1], [1, 1], [1, 1]], dtype=np.float32)
    _, pos = _line([50, 0, 0, 0])
    idx, _ = metrics.top1_candidates(desc, times, 2.0)
    assert idx[3] == expected
    near = metrics.distance_to_past(pos, times, 2.0)
    assert near[3] == (0.0 if expected == 1 else 50.0)
    np.testing.assert_array_equal(metrics.searchable_count(times, 2.0), [0, 0, 0, 1 + expected])


def _brute_top1(desc, times, excl):
    x = desc.astype(np.float64)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    d[~(times[None, :] < times[:, None] - excl)] = np.inf
    idx = np.where(np.isinf(d.min(1)), -1, d.argmin(1))
    return idx, d.min(1)


@pytest.mark.parametrize("chunk", [1, 3, 64, 1000])
def test_chunked_search_matches_brute_force(chunk):
    rng = np.random.default_rng(0)
    n = 300
    times = np.cumsum(rng.choice([0.0, 0.1, 0.25], size=n))  # repeated stamps included
    desc = rng.standard_normal((n, 16)).astype(np.float32)
    idx, dist = metrics.top1_candidates(desc, times, 3.0, chunk=chunk)
    ref_idx, ref_dist = _brute_top1(desc, times, 3.0)
    assert np.count_nonzero(ref_idx == -1) > 5  # the start of the stream is really skipped
    np.testing.assert_array_equal(idx, ref_idx)
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-5)


def _random_past(seed: int, n: int, size_m: float):
    """n random positions (n, 3) in a size_m cube, 0.5 s apart, and their brute-force (n, n) distances to
    every frame older than a 4 s exclusion window (inf elsewhere)."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, size_m, (n, 3))
    times = np.arange(n) * 0.5
    d = np.linalg.norm(pos[:, None] - pos[None], axis=2)
    d[~(times[None, :] < times[:, None] - 4.0)] = np.inf
    return pos, times, d


def test_distance_to_past_matches_brute_force():
    pos, times, d = _random_past(1, 250, 40.0)
    np.testing.assert_allclose(metrics.distance_to_past(pos, times, 4.0), d.min(1))
    d2 = np.linalg.norm(pos[:, None, :2] - pos[None, :, :2], axis=2)
    d2[np.isinf(d)] = np.inf
    np.testing.assert_allclose(metrics.distance_to_past(pos, times, 4.0, planar=True), d2.min(1))


def test_distance_to_past_rank_is_the_kth_nearest_searchable_frame():
    pos, times, d = _random_past(2, 300, 30.0)
    for rank in (1, 2, 3, 7):
        want = np.sort(d, axis=1)[:, rank - 1]  # inf where fewer than rank frames are searchable
        np.testing.assert_allclose(metrics.distance_to_past(pos, times, 4.0, rank=rank), want)
    with pytest.raises(ValueError, match="rank"):
        metrics.distance_to_past(pos, times, 4.0, rank=0)


def test_distance_to_past_rank_across_blocks(monkeypatch):
    """Small blocks (a few query rows each) give the same k-th distances as one block."""
    rng = np.random.default_rng(3)
    pos, times = rng.uniform(0, 20, (120, 3)), np.arange(120) * 0.5
    want = metrics.distance_to_past(pos, times, 4.0, rank=3)
    monkeypatch.setattr(metrics, "_PAIRS_PER_BLOCK", 500)  # 4-5 rows per block at N = 120
    np.testing.assert_array_equal(metrics.distance_to_past(pos, times, 4.0, rank=3), want)
    assert np.isinf(want[:11]).all() and np.isfinite(want[11:]).all()  # frame i has i - 8 searchable frames


@pytest.mark.parametrize("pairs_per_block", [None, 500])
def test_marginal_revisits_count_the_searchable_frames_within_the_radius(monkeypatch, pairs_per_block):
    """revisit: >= 1 searchable frame within r; marginal: a revisit with fewer than min_support, in one
    block or in blocks of a few rows."""
    if pairs_per_block:
        monkeypatch.setattr(metrics, "_PAIRS_PER_BLOCK", pairs_per_block)
    pos, times, d = _random_past(4, 200, 25.0)
    within = (d <= 6.0).sum(axis=1)
    for m in (1, 2, 4):
        revisit, marginal = metrics.marginal_revisits(pos, times, 6.0, 4.0, m)
        np.testing.assert_array_equal(revisit, within >= 1)
        np.testing.assert_array_equal(marginal, (within >= 1) & (within < m))
    assert ((within >= 1) & (within < 4)).any() and (within >= 4).any()  # both kinds occur


def test_min_support_leaves_marginal_revisits_out_of_every_count():
    """Query 5 has one database frame within 5 m (frame 2: 4.5 m), query 6 has three (frames 0-2): with
    min_support 3 query 5 is marginal, counted neither as a revisit nor as a TP / FP / FN / TN."""
    _, pos = _line([0, 1, 2, 50, 80, 6.5, 1.5])
    times = np.arange(7.0)
    desc = np.c_[np.array([0, 1, 2, 9, 20, 2.1, 1.4]), np.zeros(7)]
    plain = metrics.evaluate_sequence(desc, pos, times, 5.0, 2.5)
    strict = metrics.evaluate_sequence(desc, pos, times, 5.0, 2.5, min_support=3)
    assert (plain["n_revisits"], plain["n_queries"], plain["n_marginal"]) == (2, 4, 0)
    assert (strict["n_revisits"], strict["n_queries"], strict["n_marginal"]) == (1, 3, 1)
    assert strict["tp"] + strict["fp"] + strict["fn"] + strict["tn"] + strict["ignored"] == 3
    assert strict["settings"]["min_support"] == 3
    revisit, marginal = metrics.marginal_revisits(pos, times, 5.0, 2.5, 3)
    np.testing.assert_array_equal(revisit, [0, 0, 0, 0, 0, 1, 1])
    np.testing.assert_array_equal(marginal, [0, 0, 0, 0, 0, 1, 0])
    # The online detector's own decisions follow the same rule: a closure of a marginal query counts nowhere.
    closed = np.array([-1, -1, -1, -1, -1, 2, 1])
    assert metrics.detection_scores(closed, pos, times, 5.0, 2.5)["tp"] == 2
    s = metrics.detection_scores(closed, pos, times, 5.0, 2.5, min_support=3)
    assert (s["tp"], s["fp"], s["fn"], s["n_revisits"], s["n_marginal"]) == (1, 0, 0, 1, 1)
    with pytest.raises(ValueError, match="min_support"):
        metrics.evaluate_sequence(desc, pos, times, 5.0, 2.5, min_support=0)


# ==== outcomes and F1max ====

def test_toy_sequence_scores():
    # Sweep: 0.1 -> TP1 FN2 (F1 1/2); 0.2 -> +FP (2/5); 0.3 -> +FP, one FN fewer (2/5); 0.4 -> TP2 FP2 FN0 (2/3).
    desc, pos, times, excl = _toy()
    r = metrics.evaluate_sequence(desc, pos, times, revisit_radius_m=5.0, exclusion_s=excl)
    assert r["max_f1"] == pytest.approx(2 / 3)
    assert r["threshold"] == pytest.approx(0.4, rel=1e-6)
    assert (r["precision"], r["recall"]) == (pytest.approx(0.5), pytest.approx(1.0))
    assert (r["tp"], r["fp"], r["fn"], r["tn"], r["ignored"]) == (2, 2, 0, 0, 0)
    assert r["recall_at_1"] == pytest.approx(2 / 3)
    assert (r["n_frames"], r["n_queries"], r["n_skipped"], r["n_revisits"]) == (7, 4, 3, 3)
    assert r["n_marginal"] == 0
    assert r["settings"] == {"revisit_radius_m": 5.0, "fp_radius_m": 5.0, "exclusion_s": 2.5, "min_support": 1,
                             "planar": False, "distance": "l2", "sweep": "exact"}
    json.dumps(r, allow_nan=False)


def test_accepted_non_revisit_is_false_positive():
    desc, pos, times, excl = _toy()
    idx, dist = metrics.top1_candidates(desc, times, excl)
    o = metrics.loop_closure_outcomes(idx, dist, pos, times, 5.0, excl)
    np.testing.assert_array_equal(o.query, [3, 4, 5, 6])
    np.testing.assert_array_equal(o.revisit, [True, False, True, True])
    # Query 4 (no revisit) is a TN while rejected and becomes an FP once its 0.2 is accepted.
    assert metrics.confusion_at(o, 0.15) == metrics.Confusion(tp=1, fp=0, fn=2, tn=1, ignored=0)
    assert metrics.confusion_at(o, 0.25) == metrics.Confusion(tp=1, fp=1, fn=2, tn=0, ignored=0)
    # Query 5 (a revisit with a wrong top-1) is an FN while rejected, then an FP only.
    assert metrics.confusion_at(o, 0.35) == metrics.Confusion(tp=1, fp=2, fn=1, tn=0, ignored=0)


def _grey_case(fp_radius_m, planar=False):
    """Frame 0 at the origin is every query's top-1 (descriptor distances 0.1..0.4).

    query 1 at (5, 0, 0):     top-1 5 m    -> correct (boundary is inclusive), revisit
    query 2 at (0, 20, 0):    top-1 20 m   -> grey zone (boundary inclusive); nearest frame 20 m
    query 3 at (0, -20.5, 0): top-1 20.5 m -> wrong
    query 4 at (0, 0, 12):    top-1 12 m in 3-D (grey), 0 m planar (correct, revisit)
    """
    pos = np.array([[0, 0, 0], [5, 0, 0], [0, 20, 0], [0, -20.5, 0], [0, 0, 12]], dtype=np.float64)
    idx = np.array([-1, 0, 0, 0, 0])
    dist = np.array([np.inf, 0.1, 0.2, 0.3, 0.4])
    return metrics.loop_closure_outcomes(idx, dist, pos, np.arange(5.0), 5.0, 0.5, fp_radius_m, planar)


def test_grey_zone_is_ignored():
    o = _grey_case(20.0)
    np.testing.assert_array_equal(o.correct, [True, False, False, False])
    np.testing.assert_array_equal(o.wrong, [False, False, True, False])
    assert metrics.confusion_at(o, 1.0) == metrics.Confusion(tp=1, fp=1, fn=0, tn=0, ignored=2)
    # Without a grey zone the same matches are false positives.
    assert metrics.confusion_at(_grey_case(None), 1.0) == metrics.Confusion(tp=1, fp=3, fn=0, tn=0, ignored=0)


def test_planar_ignores_height():
    o = _grey_case(20.0, planar=True)
    np.testing.assert_array_equal(o.revisit, [True, False, False, True])
    np.testing.assert_array_equal(o.correct, [True, False, False, True])
    assert metrics.recall_at_1(o) == 1.0


@pytest.mark.parametrize("order", [[0, 1, 2, 3, 4], [1, 0, 4, 3, 2]])
def test_ties_are_accepted_together(order):
    # A TP and an FP tied at 0.2 (TP1 FP1 FN1 -> 1/2), then a TP and two FPs tied at 0.9
    # (TP2 FP3 FN0 -> 4/7). Splitting the first tie (TP1 FP0 FN1 -> 2/3) would pick 0.2.
    cols = ([0.2, 0.2, 0.9, 0.9, 0.9], [True, False, True, False, False],
            [True, False, True, False, False], [False, True, False, True, True])
    o = _outcomes(*(np.asarray(c)[order] for c in cols))
    thresholds, tp, fp, fn = metrics.threshold_sweep(o)
    np.testing.assert_array_equal(thresholds, [0.2, 0.9])
    np.testing.assert_array_equal(np.c_[tp, fp, fn], [[1, 1, 1], [2, 3, 0]])
    best = metrics.max_f1(o)
    assert best.f1 == pytest.approx(4 / 7)
    assert best.threshold == 0.9
    assert best.counts == metrics.Confusion(tp=2, fp=3, fn=0, tn=0, ignored=0)


def test_exact_sweep_beats_coarse_grid():
    # TP at 0.101, FP at 0.104: only a threshold between them reaches TP1 FP0 FN1 -> 2/3.
    o = _outcomes([0.101, 0.104, 0.9], [True, False, True], [True, False, False], [False, True, True])
    grid = max(metrics.confusion_at(o, tau).f1 for tau in np.linspace(0.0, 2.0, 21))
    best = metrics.max_f1(o)
    assert grid == pytest.approx(0.5)
    assert best.f1 == pytest.approx(2 / 3)
    assert best.threshold == 0.101
    assert (best.precision, best.recall) == (1.0, 0.5)


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_sweep_matches_confusion_at_every_threshold(seed):
    rng = np.random.default_rng(seed)
    q = 300
    rev = rng.random(q) < 0.6
    cor = rev & (rng.random(q) < 0.6)
    wro = ~cor & (rng.random(q) < 0.7)  # the rest is grey
    o = _outcomes(np.round(rng.random(q), 2), rev, cor, wro)  # rounding creates many ties
    thresholds, tp, fp, fn = metrics.threshold_sweep(o)
    np.testing.assert_array_equal(thresholds, np.unique(o.dist))
    ref = [metrics.confusion_at(o, tau) for tau in thresholds]
    np.testing.assert_array_equal(np.c_[tp, fp, fn], [[c.tp, c.fp, c.fn] for c in ref])
    f1 = [c.f1 for c in ref]
    best = metrics.max_f1(o)
    assert best.f1 == pytest.approx(max(f1))
    assert best.threshold == thresholds[int(np.argmax(f1))]


def test_no_revisit_gives_zero_not_nan():
    # Frames 100 m apart on a line: nothing is a revisit, every accepted match is an FP.
    rng = np.random.default_rng(3)
    _, pos = _line(np.arange(20) * 100.0)
    desc = rng.standard_normal((20, 4)).astype(np.float32)
    r = metrics.evaluate_sequence(desc, pos, np.arange(20.0), 5.0, 1.5)
    assert (r["max_f1"], r["recall_at_1"], r["precision"], r["recall"]) == (0.0, 0.0, 0.0, 0.0)
    assert r["threshold"] is None
    assert (r["tp"], r["fp"], r["fn"], r["tn"], r["n_revisits"], r["n_queries"]) == (0, 0, 0, 18, 0, 18)
    json.dumps(r, allow_nan=False)


def test_every_query_skipped():
    desc, pos, times, _ = _toy()
    r = metrics.evaluate_sequence(desc, pos, times, 5.0, exclusion_s=10.0)
    assert (r["n_queries"], r["n_skipped"], r["max_f1"], r["recall_at_1"]) == (0, 7, 0.0, 0.0)


def test_revisits_without_any_correct_top1():
    o = _outcomes([0.1, 0.2], [True, True], [False, False], [True, True])
    best = metrics.max_f1(o)
    assert (best.f1, best.threshold, best.counts.fn) == (0.0, -np.inf, 2)
    assert metrics.recall_at_1(o) == 0.0


def test_bad_inputs_raise():
    desc, pos, times, excl = _toy()
    with pytest.raises(ValueError, match="times"):
        metrics.top1_candidates(desc, times[::-1], excl)
    with pytest.raises(ValueError, match="exclusion_s"):
        metrics.top1_candidates(desc, times, -1.0)
    with pytest.raises(ValueError, match="desc"):
        metrics.top1_candidates(np.where(desc == 20, np.nan, desc), times, excl)
    with pytest.raises(ValueError, match="positions"):
        metrics.evaluate_sequence(desc, pos[:, :2], times, 5.0, excl)
    with pytest.raises(ValueError, match="revisit_radius_m"):
        metrics.evaluate_sequence(desc, pos, times, 0.0, excl)
    with pytest.raises(ValueError, match="fp_radius_m"):
        metrics.evaluate_sequence(desc, pos, times, 5.0, excl, fp_radius_m=2.0)
    idx, dist = metrics.top1_candidates(desc, times, excl)
    with pytest.raises(ValueError, match="top1_idx"):  # computed with another exclusion window
        metrics.loop_closure_outcomes(idx, dist, pos, times, 5.0, exclusion_s=0.5)


# ==== continual metrics over the step x environment matrix ====

# Row i = after step i, column j = environment j. Env 0 goes 70 -> 80 -> 75; env 1 scored 90
# before it was learned (row 0), which the chosen L_t must ignore.
MATRIX = np.array([[70.0, 90.0, 10.0],
                   [80.0, 60.0, 20.0],
                   [75.0, 50.0, 65.0]])


def test_mean_f1_is_mean_of_last_row():
    assert metrics.mean_f1(MATRIX) == pytest.approx((75 + 50 + 65) / 3)


def test_forgetting_uses_rows_after_learning():
    # env 0: max(70, 80) - 75 = 5; env 1: max(60) - 50 = 10 (the earlier 90 is ignored) -> F = 7.5
    np.testing.assert_allclose(metrics.forgetting_per_env(MATRIX), [5.0, 10.0])
    assert metrics.forgetting(MATRIX) == pytest.approx(7.5)


def test_forgetting_negative_when_final_model_improves():
    assert metrics.forgetting([[50.0, 0.0], [60.0, 70.0]]) == pytest.approx(-10.0)


def test_backward_transfer():
    # ((75 - 70) + (50 - 60)) / 2
    assert metrics.backward_transfer(MATRIX) == pytest.approx(-2.5)


@pytest.mark.parametrize("fn", [metrics.mean_f1, metrics.forgetting, metrics.backward_transfer])
@pytest.mark.parametrize("bad", [np.zeros((2, 3)), np.zeros(3), np.array([[1.0, np.nan], [1.0, 1.0]])])
def test_matrix_validation(fn, bad):
    with pytest.raises(ValueError, match="matrix"):
        fn(bad)


def test_forgetting_needs_two_steps():
    assert metrics.mean_f1([[42.0]]) == 42.0
    with pytest.raises(ValueError, match="T >= 2"):
        metrics.forgetting([[42.0]])


def test_bootstrap_draws_are_the_max_f1_of_the_resampled_queries():
    # Each draw's weighted sweep must equal max_f1 of the queries it resampled, repeated as often as drawn.
    rng = np.random.default_rng(5)
    q = 120
    rev = rng.random(q) < 0.6
    cor = rev & (rng.random(q) < 0.6)
    o = _outcomes(np.round(rng.random(q), 2), rev, cor, ~cor & (rng.random(q) < 0.7))
    draws = metrics.bootstrap_max_f1(o, draws=20, block=7, seed=3)
    # the same resamples, rebuilt from the generator the function uses
    starts = np.random.default_rng(3).integers(0, q - 7 + 1, size=(20, -(-q // 7)))
    for d, s in zip(draws, starts):
        rows = (s[:, None] + np.arange(7)).ravel()[:q]
        sub = _outcomes(o.dist[rows], o.revisit[rows], o.correct[rows], o.wrong[rows])
        assert d == pytest.approx(metrics.max_f1(sub).f1)
    assert np.array_equal(draws, metrics.bootstrap_max_f1(o, draws=20, block=7, seed=3))  # seeded
    for per_chunk in (1, 3):  # draws swept a few at a time (as at 30 000 queries) are the same draws
        assert np.array_equal(draws, metrics.bootstrap_max_f1(o, draws=20, block=7, seed=3,
                                                              chunk_elements=per_chunk * q))
    with pytest.raises(ValueError, match='chunk_elements >= 1'):
        metrics.bootstrap_max_f1(o, chunk_elements=0)
    wide = metrics.bootstrap_max_f1(o, draws=400)
    best = metrics.max_f1(o).f1
    assert np.percentile(wide, 2.5) < best < np.percentile(wide, 97.5) and wide.std() > 0


def test_evaluate_sequence_reports_the_percentiles_of_its_seeded_bootstrap():
    desc, pos, times, exclusion = _toy()
    idx, dist = metrics.top1_candidates(desc, times, exclusion)
    o = metrics.loop_closure_outcomes(idx, dist, pos, times, 5.0, exclusion)
    for seed in (0, 3):
        draws = []
        res = metrics.evaluate_sequence(desc, pos, times, revisit_radius_m=5.0, exclusion_s=exclusion,
                                        draws_out=draws, bootstrap_seed=seed)
        expected = metrics.bootstrap_max_f1(o, seed=seed)
        np.testing.assert_array_equal(draws[0], expected)
        assert res['max_f1_ci95'] == [np.percentile(expected, 2.5), np.percentile(expected, 97.5)]
    json.dumps(res)  # still JSON-able


def test_environment_row_averages_the_sequences_and_their_draws():
    """An environment's score is the mean over its sequences; its interval, the percentiles of the mean draw
    (draw d of every sequence averaged), not of either sequence's own."""
    a, b = np.linspace(0.0, 1.0, 101), np.full(101, 0.5)  # mean draws: 0.25 .. 0.75 in steps of 0.005
    row = metrics.environment_row('roads', [{'sequence': 'x', 'max_f1': 0.9, 'recall_at_1': 0.6},
                                            {'sequence': 'y', 'max_f1': 0.5, 'recall_at_1': 0.2}], [a, b])
    assert row['max_f1'] == pytest.approx(0.7) and row['recall_at_1'] == pytest.approx(0.4)
    assert row['max_f1_ci95'] == pytest.approx([0.25 + 0.5 * 0.025, 0.25 + 0.5 * 0.975])
    assert [r['sequence'] for r in row['sequences']] == ['x', 'y']


def test_each_test_sequence_of_an_environment_resamples_with_its_own_seed():
    """Two identical test sequences: with one bootstrap seed for both, their draws would be equal and the
    environment's interval that of one sequence, as if the second added nothing."""
    from types import SimpleNamespace
    rng = np.random.default_rng(0)
    n = 60  # a 30-frame loop driven twice, 1 s and 2 m apart: the second lap revisits the first
    x = 2.0 * (np.arange(n) % 30)
    base = rng.standard_normal((30, 4, 8))
    sc = np.abs(base[np.arange(n) % 30] + 0.3 * rng.standard_normal((n, 4, 8))).astype(np.float32)
    seq = SimpleNamespace(name='s', descriptors=sc, times=np.arange(n, dtype=np.float64),
                          positions=np.c_[x, np.zeros(n), np.zeros(n)])
    env = SimpleNamespace(name='e', tests=[seq, seq], eval={'revisit_radius_m': 3.0, 'fp_radius_m': None,
                                                             'exclusion_s': 10.0, 'min_support': 1})
    row = metrics.evaluate_scan_context([env], num_candidates=5)[0]
    first, second = (r['max_f1_ci95'] for r in row['sequences'])
    assert row['sequences'][0]['max_f1'] == row['sequences'][1]['max_f1'] > 0
    assert first != second
