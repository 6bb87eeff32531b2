"""Loop-closure and continual-learning metrics (OCLPlace Sec. V-E, Eq. 18-22), as pure numpy functions;
`evaluate_environments` embeds the test sequences of each environment with a model and scores them, and
`evaluate_scan_context` scores the training-free Scan Context descriptors by the same rules.

Loop closure on one sequence (Eq. 18-20), online protocol (the single-session convention of LoGG3D-Net,
csiro-robotics/LoGG3D-Net evaluation/eval_sequence.py, and InCloud, eval/eval_singlesession.py):
  * Frames are in time order. For query i the *searchable* frames are those with
    times[j] < times[i] - exclusion_s (strictly older than the exclusion window).
  * The top-1 candidate is the searchable frame nearest in plain L2 descriptor distance d.
    Queries with no searchable frame are skipped (counted, never scored).
  * The query is a *revisit* if some searchable frame lies within revisit_radius_m (metres,
    3-D, or 2-D x-y with planar=True). With min_support = m > 1 (eval.min_support; 1, the usual
    rule, on real data: the paper states none) a revisit with fewer than m searchable frames within
    the radius is *marginal* and, like a skipped query, never scored.
  * At threshold tau the candidate is accepted iff d <= tau. Accepted and the top-1 within
    revisit_radius_m -> TP; accepted and the top-1 beyond fp_radius_m -> FP (this includes
    queries that are not revisits); accepted and the top-1 in the grey zone
    (revisit_radius_m, fp_radius_m] -> ignored; rejected revisit -> FN; rejected non-revisit -> TN.
    An accepted wrong top-1 is an FP only, never also an FN. fp_radius_m defaults to
    revisit_radius_m (no grey zone).
  * P = TP / (TP + FP), R = TP / (TP + FN), F1 = 2PR / (P + R) = 2TP / (2TP + FP + FN), and
    F1max is the exact maximum over every distinct top-1 distance (no fixed grid).
  * R@1 = share of revisit queries whose top-1 lies within revisit_radius_m (no threshold).

Continual learning over the (T, T) F1 matrix: mF1 (Eq. 21), forgetting (Eq. 22) and backward transfer, in
utils/cl_scores.py and re-exported here.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# the continual-learning scores of the F1 matrix live in utils (the record loader checks against them)
from utils.cl_scores import backward_transfer, forgetting, forgetting_per_env, mean_f1  # noqa: F401

DEFAULT_CHUNK = 512  # queries per matrix product: 61 MB float32 scratch at N = 30 000; fastest of 128-1024
_PAIRS_PER_BLOCK = 1 << 22  # position pairs per block of the revisit search: 32 MB of float64 scratch


# ==== input checks ====

def _check_times(times: np.ndarray, n: int | None = None) -> np.ndarray:
    t = np.asarray(times, dtype=np.float64)
    if t.ndim != 1 or (n is not None and t.shape[0] != n):
        raise ValueError(f"times: expected shape ({'N' if n is None else n},), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("times: every entry must be finite (seconds)")
    if np.any(np.diff(t) < 0):
        raise ValueError("times: must be sorted non-decreasing (frames in stream order)")
    return t


def _check_length(name: str, value: float, allow_zero: bool) -> float:
    value = float(value)
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ValueError(f"{name}: must be finite and {'>= 0' if allow_zero else '> 0'}, got {value}")
    return value


def _check_positions(positions: np.ndarray, n: int | None, planar: bool) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or (n is not None and p.shape[0] != n):
        raise ValueError(f"positions: expected shape ({'N' if n is None else n}, 3) in metres, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("positions: every entry must be finite (metres)")
    return p[:, :2] if planar else p


def _check_chunk(chunk: int) -> int:
    if int(chunk) != chunk or chunk < 1:
        raise ValueError(f"chunk: must be a positive integer, got {chunk}")
    return int(chunk)


# ==== search: top-1 among frames older than the exclusion window ====

def searchable_count(times: np.ndarray, exclusion_s: float) -> np.ndarray:
    """(N,) int k such that frame j is searchable for query i  <=>  times[j] < times[i] - exclusion_s  <=>  j < k[i].

    Sorted times make the searchable set a prefix, and k is non-decreasing. Raises ValueError on
    unsorted or non-finite times or a negative exclusion_s (seconds).
    """
    exclusion_s = _check_length("exclusion_s", exclusion_s, allow_zero=True)
    t = _check_times(times)
    # side='left': k[i] is the first j with times[j] >= times[i] - exclusion_s, so a frame exactly
    # exclusion_s older than the query is not searchable.
    return np.searchsorted(t, t - exclusion_s, side="left")


def top1_candidates(desc: np.ndarray, times: np.ndarray, exclusion_s: float,
                    chunk: int = DEFAULT_CHUNK) -> tuple[np.ndarray, np.ndarray]:
    """Nearest older frame of every query: (idx (N,) int64, dist (N,) float64); -1 / inf when none.

    desc: (N, D) descriptors (cast to float32), times: (N,) seconds, sorted non-decreasing.
    For query i the candidates are frames j with times[j] < times[i] - exclusion_s; idx[i] is the
    one with the smallest plain L2 distance and dist[i] that distance.

    Ranking uses |x|^2 - 2 q.x (|q - x|^2 less the constant |q|^2) from float32 matrix products
    over blocks of `chunk` queries against their searchable prefix only (causality halves the
    work); dist is then recomputed directly as |q - x| for the chosen frame, so it carries no cancellation error.
    (Near-ties closer than ~1e-6 |x|^2 in squared distance may resolve to either frame.)
    Memory: the (N, D) float32 copy of desc (none if already float32 and contiguous) plus
    O(chunk * N) scratch.
    """
    x = np.ascontiguousarray(desc, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] < 1:
        raise ValueError(f"desc: expected shape (N, D) with D >= 1, got {x.shape}")
    n = x.shape[0]
    chunk = _check_chunk(chunk)
    k = searchable_count(_check_times(times, n), exclusion_s)
    sq = np.einsum("ij,ij->i", x, x)  # (N,) squared norms; inf/nan here means a non-finite row
    if not np.all(np.isfinite(sq)):
        raise ValueError("desc: every row must be finite (squared norm within float32 range)")

    idx = np.full(n, -1, dtype=np.int64)
    dist = np.full(n, np.inf, dtype=np.float64)
    first = int(np.count_nonzero(k == 0))  # k is non-decreasing: queries [0, first) have no candidate
    for a in range(first, n, chunk):
        b = min(a + chunk, n)
        lo, hi = int(k[a]), int(k[b - 1])  # every query of the block searches [0, lo); some also [lo, hi)
        # |x_j|^2 - 2 q.x_j: the squared distance less |q|^2, which does not change the argmin
        d2 = x[a:b] @ x[:hi].T  # (c, hi) float32
        d2 *= -2.0
        d2 += sq[None, :hi]
        tail = d2[:, lo:hi]  # view: mask columns j >= k[i] (too recent for query i)
        tail[np.arange(lo, hi)[None, :] >= k[a:b, None]] = np.inf
        best = np.argmin(d2, axis=1)
        diff = x[a:b] - x[best]  # (c, D)
        idx[a:b] = best
        dist[a:b] = np.sqrt(np.einsum("ij,ij->i", diff, diff, dtype=np.float64))
    return idx, dist


def distance_to_past(positions: np.ndarray, times: np.ndarray, exclusion_s: float,
                     planar: bool = False, rank: int = 1) -> np.ndarray:
    """(N,) float64 metres from each frame to its rank-th nearest searchable frame (inf when fewer).

    positions: (N, 3) metres; distance in 3-D, or in x-y only when planar. Searchable as in
    top1_candidates. Exact differences (no |a|^2+|b|^2-2ab) so radius boundaries are honoured;
    blocks keep the scratch at about 32 MB whatever N. rank = m answers "do m frames lie within r?"
    (eval.min_support).
    """
    if isinstance(rank, bool) or not isinstance(rank, (int, np.integer)) or rank < 1:
        raise ValueError(f"rank: expected an int >= 1, got {rank!r}")
    p = _check_positions(positions, None, planar)
    n = p.shape[0]
    k = searchable_count(_check_times(times, n), exclusion_s)
    out = np.full(n, np.inf)
    rows = max(1, _PAIRS_PER_BLOCK // max(n, 1))
    for a in range(int(np.count_nonzero(k < rank)), n, rows):
        b = min(a + rows, n)
        lo, hi = int(k[a]), int(k[b - 1])
        d2 = np.zeros((b - a, hi))
        for axis in range(p.shape[1]):
            d2 += np.square(p[a:b, None, axis] - p[None, :hi, axis])
        tail = d2[:, lo:hi]
        tail[np.arange(lo, hi)[None, :] >= k[a:b, None]] = np.inf
        nearest = d2.min(axis=1) if rank == 1 else np.partition(d2, rank - 1, axis=1)[:, rank - 1]
        out[a:b] = np.sqrt(nearest)
    return out


def marginal_revisits(positions: np.ndarray, times: np.ndarray, revisit_radius_m: float, exclusion_s: float,
                      min_support: int, planar: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(revisit (N,) bool, marginal (N,) bool): a frame is a revisit when some searchable frame lies within
    the radius; a revisit is marginal when fewer than min_support do. One frame at the radius's edge makes
    a coin flip of a query, not a measurement, so eval.min_support > 1 leaves marginal queries out of every
    count; min_support = 1 (the usual rule; the paper states none) marks none."""
    if isinstance(min_support, bool) or not isinstance(min_support, (int, np.integer)) or min_support < 1:
        raise ValueError(f"min_support: expected an int >= 1, got {min_support!r}")
    near = distance_to_past(positions, times, exclusion_s, planar) <= revisit_radius_m
    if min_support == 1:
        return near, np.zeros_like(near)
    supported = distance_to_past(positions, times, exclusion_s, planar, rank=min_support) <= revisit_radius_m
    return near, near & ~supported


# ==== outcomes and scores ====

@dataclass(frozen=True)
class LoopClosureOutcomes:
    """Threshold-free labels of the Q evaluated queries of one sequence; arrays are (Q,).

    query: frame index; dist: top-1 descriptor distance (accepted iff dist <= threshold);
    revisit: some searchable frame within the revisit radius; correct: top-1 within the revisit
    radius (TP if accepted); wrong: top-1 beyond the FP radius (FP if accepted). Neither correct
    nor wrong = grey zone. n_skipped: queries with no searchable frame, n_marginal: revisit queries with
    fewer than min_support searchable frames within the radius (marginal_revisits); both are left out of
    every count.
    """
    query: np.ndarray
    dist: np.ndarray
    revisit: np.ndarray
    correct: np.ndarray
    wrong: np.ndarray
    n_skipped: int
    n_marginal: int = 0

    def __post_init__(self) -> None:
        q = np.shape(self.query)
        if np.ndim(self.query) != 1 or any(np.shape(a) != q for a in (self.dist, self.revisit,
                                                                     self.correct, self.wrong)):
            raise ValueError("LoopClosureOutcomes: query, dist, revisit, correct, wrong need one (Q,) shape")
        if np.any(self.correct & self.wrong) or np.any(self.correct & ~self.revisit):
            raise ValueError("LoopClosureOutcomes: correct must exclude wrong and imply revisit")
        if not np.all(np.isfinite(self.dist)):
            raise ValueError("LoopClosureOutcomes: dist must be finite for evaluated queries")


@dataclass(frozen=True)
class Confusion:
    """Counts at one threshold; precision, recall and f1 are 0.0 where undefined (no NaN)."""
    tp: int
    fp: int
    fn: int
    tn: int
    ignored: int  # accepted with the top-1 in the grey zone

    @property
    def precision(self) -> float:
        return self.tp / (self.tp + self.fp) if self.tp else 0.0

    @property
    def recall(self) -> float:
        return self.tp / (self.tp + self.fn) if self.tp else 0.0

    @property
    def f1(self) -> float:
        return 2 * self.tp / (2 * self.tp + self.fp + self.fn) if self.tp else 0.0


@dataclass(frozen=True)
class MaxF1:
    """Best operating point: accept iff dist <= threshold. threshold = -inf (accept nothing) when no
    threshold yields a TP, which covers sequences with no revisit; f1 is then 0.0."""
    f1: float
    threshold: float
    precision: float
    recall: float
    counts: Confusion


def loop_closure_outcomes(top1_idx: np.ndarray, top1_dist: np.ndarray, positions: np.ndarray,
                          times: np.ndarray, revisit_radius_m: float, exclusion_s: float,
                          fp_radius_m: float | None = None, planar: bool = False,
                          min_support: int = 1) -> LoopClosureOutcomes:
    """Label every query from its top-1 (as returned by top1_candidates with the same exclusion_s).

    positions: (N, 3) metres; times: (N,) seconds, sorted. Radii compare with <=: a top-1 at exactly
    revisit_radius_m is correct, one at exactly fp_radius_m is in the grey zone. fp_radius_m=None
    means fp_radius_m = revisit_radius_m. Marginal revisits (marginal_revisits with min_support) are left
    out. Raises ValueError when a top-1 is not searchable or the skipped queries do not match the exclusion
    window.
    """
    idx = np.asarray(top1_idx)
    d = np.asarray(top1_dist, dtype=np.float64)
    n = idx.shape[0] if idx.ndim == 1 else -1
    if idx.ndim != 1 or d.shape != idx.shape or not np.issubdtype(idx.dtype, np.integer):
        raise ValueError(f"top1_idx, top1_dist: expected (N,) int and (N,) float, got {idx.shape}, {d.shape}")
    revisit_radius_m = _check_length("revisit_radius_m", revisit_radius_m, allow_zero=False)
    fp_radius_m = revisit_radius_m if fp_radius_m is None else _check_length("fp_radius_m", fp_radius_m, True)
    if fp_radius_m < revisit_radius_m:
        raise ValueError(f"fp_radius_m: must be >= revisit_radius_m ({revisit_radius_m}), got {fp_radius_m}")
    p = _check_positions(positions, n, planar)
    k = searchable_count(_check_times(times, n), exclusion_s)
    has = k > 0
    if np.any((idx >= 0) != has) or np.any(idx[has] >= k[has]):
        raise ValueError("top1_idx: must be -1 exactly where no frame is searchable and otherwise a "
                         "searchable frame (same times and exclusion_s as top1_candidates)")
    near, marginal = marginal_revisits(positions, times, revisit_radius_m, exclusion_s, min_support, planar)
    q = np.flatnonzero(has & ~marginal)
    geo = np.linalg.norm(p[q] - p[idx[q]], axis=1)  # metres from each query to its top-1
    correct = geo <= revisit_radius_m
    # A correct top-1 is itself a searchable frame within the radius; or-ing it in keeps that true
    # when the two distance computations differ in the last bit at the boundary (such a query is not
    # tested for min_support: a last-bit case at the radius, left as it is).
    revisit = near[q] | correct
    return LoopClosureOutcomes(query=q, dist=d[q], revisit=revisit, correct=correct, wrong=geo > fp_radius_m,
                               n_skipped=int(np.count_nonzero(~has)), n_marginal=int(np.count_nonzero(marginal)))


def confusion_at(outcomes: LoopClosureOutcomes, threshold: float) -> Confusion:
    """Counts when accepting every query with dist <= threshold (rules in the module docstring)."""
    o = outcomes
    acc = o.dist <= threshold
    tp = int(np.count_nonzero(acc & o.correct))
    fp = int(np.count_nonzero(acc & o.wrong))
    return Confusion(tp=tp, fp=fp,
                     fn=int(np.count_nonzero(~acc & o.revisit)),
                     tn=int(np.count_nonzero(~acc & ~o.revisit)),
                     ignored=int(np.count_nonzero(acc)) - tp - fp)


def threshold_sweep(outcomes: LoopClosureOutcomes) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(thresholds, tp, fp, fn), each (U,), at every distinct top-1 distance, ascending.

    Sort by distance and take cumulative TP, FP and accepted-revisit counts at the end of each run
    of equal distances, so queries tied at one distance are accepted together. O(Q log Q); the
    rows are the points of the precision-recall curve.
    """
    thresholds, tp, fp, fn = _weighted_sweep(outcomes, np.ones((1, outcomes.dist.size), dtype=np.int64))
    return thresholds, tp[0], fp[0], fn[0]


def _weighted_sweep(o: LoopClosureOutcomes, weight: np.ndarray) -> tuple[np.ndarray, ...]:
    """threshold_sweep with each query counted weight[b, q] times, for B weightings at once (B, Q):
    thresholds (U,), tp, fp, fn (B, U)."""
    order = np.argsort(o.dist, kind="stable")
    d = o.dist[order]
    ends = np.flatnonzero(np.r_[d[1:] != d[:-1], True]) if d.size else np.zeros(0, dtype=np.int64)
    w = weight[:, order]
    tp = np.cumsum(w * o.correct[order], axis=1)[:, ends]
    fp = np.cumsum(w * o.wrong[order], axis=1)[:, ends]
    revisit = w * o.revisit[order]
    fn = revisit.sum(axis=1, keepdims=True) - np.cumsum(revisit, axis=1)[:, ends]  # revisits still rejected
    return d[ends], tp, fp, fn


def max_f1(outcomes: LoopClosureOutcomes) -> MaxF1:
    """F1max (Eq. 18-20): the best F1 of threshold_sweep, an exact sweep with no fixed grid.

    Among thresholds with the same F1 the smallest is returned.
    """
    thresholds, tp, fp, fn = threshold_sweep(outcomes)
    f1 = np.where(tp > 0, 2 * tp / np.maximum(2 * tp + fp + fn, 1), 0.0)
    threshold = float(thresholds[int(np.argmax(f1))]) if f1.size and f1.max() > 0 else -np.inf
    counts = confusion_at(outcomes, threshold)
    return MaxF1(f1=counts.f1, threshold=threshold, precision=counts.precision, recall=counts.recall,
                 counts=counts)


def recall_at_1(outcomes: LoopClosureOutcomes) -> float:
    """Share of revisit queries whose top-1 lies within the revisit radius; 0.0 with no revisit."""
    n_rev = int(np.count_nonzero(outcomes.revisit))
    return int(np.count_nonzero(outcomes.correct)) / n_rev if n_rev else 0.0


def bootstrap_max_f1(outcomes: LoopClosureOutcomes, draws: int = 1000, block: int = 10,
                     seed: int = 0, chunk_elements: int = 1 << 22) -> np.ndarray:
    """max F1 of `draws` bootstrap resamples of the queries (draws,), float64.

    Neighbouring frames see the same place, so queries are resampled in blocks of `block` consecutive
    queries (a moving-block bootstrap; block = 1 resamples queries one by one). A resample is a vector of
    multiplicities over the queries, and the draws share weighted exact sweeps (`_weighted_sweep`), as many
    draws at a time as keep each (draws, queries) array of a sweep within chunk_elements (4M: 32 MB of float64;
    a sweep holds several, and one draw at a time when queries > chunk_elements); all 1000 draws at once took
    2 GiB at 30 000 queries. Seeded: the same outcomes give the same draws, however they are chunked.
    """
    o = outcomes
    q = o.dist.size
    if q == 0:
        return np.zeros(draws)
    if draws < 1 or block < 1 or chunk_elements < 1:
        raise ValueError(f"bootstrap_max_f1: need draws, block and chunk_elements >= 1, got {draws}, {block}, "
                         f"{chunk_elements}")
    rng = np.random.default_rng(seed)
    block = min(block, q)
    starts = rng.integers(0, q - block + 1, size=(draws, -(-q // block)))  # block starts of every draw
    best = np.empty(draws)
    step = max(1, chunk_elements // q)
    for a in range(0, draws, step):
        n = len(part := starts[a:a + step])
        rows = (part[:, :, None] + np.arange(block)).reshape(n, -1)[:, :q]  # (n, q) query indices
        flat = (rows + q * np.arange(n)[:, None]).ravel()
        weight = np.bincount(flat, minlength=n * q).reshape(n, q).astype(np.float64)  # multiplicities
        _, tp, fp, fn = _weighted_sweep(o, weight)
        best[a:a + n] = np.where(tp > 0, 2 * tp / np.maximum(2 * tp + fp + fn, 1e-12), 0.0).max(axis=1)
    return best


def evaluate_sequence(desc: np.ndarray, positions: np.ndarray, times: np.ndarray, revisit_radius_m: float,
                      exclusion_s: float, fp_radius_m: float | None = None, planar: bool = False,
                      chunk: int = DEFAULT_CHUNK, draws_out: list | None = None, min_support: int = 1,
                      bootstrap_seed: int = 0) -> dict:
    """Loop-closure scores of one sequence from (N, D) descriptors: top1_candidates, then score_top1."""
    _check_positions(positions, np.shape(desc)[0], planar)  # fail before the expensive search
    idx, dist = top1_candidates(desc, times, exclusion_s, chunk)
    return score_top1(idx, dist, positions, times, revisit_radius_m, exclusion_s, fp_radius_m, planar,
                      draws_out=draws_out, min_support=min_support, bootstrap_seed=bootstrap_seed)


def score_top1(top1_idx: np.ndarray, top1_dist: np.ndarray, positions: np.ndarray, times: np.ndarray,
               revisit_radius_m: float, exclusion_s: float, fp_radius_m: float | None = None, planar: bool = False,
               distance: str = 'l2', draws_out: list | None = None, min_support: int = 1,
               bootstrap_seed: int = 0) -> dict:
    """Loop-closure scores of one sequence as a JSON-able dict (protocol in the module docstring), from each
    query's top-1 (N,) index and distance (-1 / inf where no frame is searchable, as top1_candidates returns
    them; any search that honours the same exclusion window may supply them: Scan Context does).

    positions: (N, 3) metres; times: (N,) seconds, sorted. Keys: max_f1, recall_at_1, threshold (None when no
    threshold gives a TP), precision, recall, tp, fp, fn, tn, ignored (at the F1max threshold), n_frames,
    n_queries (scored queries: a searchable frame, not marginal), n_skipped, n_marginal, n_revisits,
    max_f1_ci95 (the 2.5 and 97.5 percentiles of `bootstrap_max_f1`, drawn with `bootstrap_seed`), and
    settings (the protocol parameters and `distance`, echoed). An environment's k-th test sequence draws with
    seed k: with one seed for all, sequences of equal length would share their block starts, and the mean of
    their draws (environment_row) would not be a mean of independent resamples.
    """
    o = loop_closure_outcomes(top1_idx, top1_dist, positions, times, revisit_radius_m, exclusion_s, fp_radius_m,
                              planar, min_support)
    best = max_f1(o)
    c = best.counts
    draws = bootstrap_max_f1(o, seed=bootstrap_seed)
    if draws_out is not None:  # the caller averages draws over an environment's sequences
        draws_out.append(draws)
    return {
        "max_f1": best.f1, "recall_at_1": recall_at_1(o),
        "max_f1_ci95": [float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5))],
        "threshold": best.threshold if np.isfinite(best.threshold) else None,
        "precision": best.precision, "recall": best.recall,
        "tp": c.tp, "fp": c.fp, "fn": c.fn, "tn": c.tn, "ignored": c.ignored,
        "n_frames": int(np.shape(top1_idx)[0]), "n_queries": int(o.query.size), "n_skipped": o.n_skipped,
        "n_marginal": o.n_marginal, "n_revisits": int(np.count_nonzero(o.revisit)),
        "settings": {"revisit_radius_m": float(revisit_radius_m),
                     "fp_radius_m": float(revisit_radius_m if fp_radius_m is None else fp_radius_m),
                     "exclusion_s": float(exclusion_s), "min_support": int(min_support), "planar": bool(planar),
                     "distance": distance, "sweep": "exact"},
    }


def detection_scores(match: np.ndarray, positions: np.ndarray, times: np.ndarray, revisit_radius_m: float,
                     exclusion_s: float, fp_radius_m: float | None = None, min_support: int = 1) -> dict:
    """Precision, recall and F1 of an online detector's own decisions on one sequence (no threshold sweep).

    match: (N,) int, the earlier frame each frame was closed with (-1: no closure); positions (N, 3) m and
    times (N,) s of the ground truth. The outcomes follow the protocol above: a closure within
    revisit_radius_m of its query is a TP, one beyond fp_radius_m (default: the revisit radius) an FP, one in
    between ignored; a revisit (a frame older than exclusion_s lies within the radius) without a closure is
    an FN; marginal revisits (marginal_revisits) count nowhere, closed or not. Keys: tp, fp, fn, ignored,
    precision, recall, f1 (0 when undefined), n_revisits, n_marginal.
    """
    match = np.asarray(match, dtype=np.int64)
    p = _check_positions(positions, match.shape[0], planar=False)
    revisit_radius_m = _check_length("revisit_radius_m", revisit_radius_m, True)
    revisit, marginal = marginal_revisits(p, times, revisit_radius_m, exclusion_s, min_support)
    fp_radius = revisit_radius_m if fp_radius_m is None else _check_length("fp_radius_m", fp_radius_m, True)
    closed = (match >= 0) & ~marginal
    revisit &= ~marginal
    dist = np.full(match.shape[0], np.inf)
    dist[closed] = np.linalg.norm(p[closed] - p[match[closed]], axis=1)
    tp = int(np.count_nonzero(closed & (dist <= revisit_radius_m)))
    fp = int(np.count_nonzero(closed & (dist > fp_radius)))
    fn = int(np.count_nonzero(revisit & ~closed))
    return {"tp": tp, "fp": fp, "fn": fn, "ignored": int(np.count_nonzero(closed)) - tp - fp,
            "precision": tp / (tp + fp) if tp + fp else 0.0, "recall": tp / (tp + fn) if tp + fn else 0.0,
            "f1": 2 * tp / (2 * tp + fp + fn) if tp else 0.0, "n_revisits": int(np.count_nonzero(revisit)),
            "n_marginal": int(np.count_nonzero(marginal))}


def environment_row(name: str, per_seq: list[dict], draws: list[np.ndarray]) -> dict:
    """An environment's result: mean max-F1 / R@1 over its sequences' score_top1 dicts (`per_seq`, each with
    its 'sequence' name) and the bootstrap 95 % interval of that mean (`draws`, one array per sequence)."""
    mean_draws = np.mean(draws, axis=0)  # an environment's score is the mean over its sequences: so are draws
    return {"env": name, "max_f1": float(np.mean([r["max_f1"] for r in per_seq])),
            "max_f1_ci95": [float(np.percentile(mean_draws, 2.5)), float(np.percentile(mean_draws, 97.5))],
            "recall_at_1": float(np.mean([r["recall_at_1"] for r in per_seq])), "sequences": per_seq}


def evaluate_environments(model, envs, device, batch: int, progress: bool = False, precision: str = 'fp32',
                          channels_last: bool = False) -> list[dict]:
    """Loop-closure results per environment (environment_row) of the network's descriptors of its test
    sequences (block bootstrap per sequence, draws averaged over the sequences; precision and channels_last:
    models.bevplace.embed_images)."""
    # Imported here, not at the top: the rest of this module is numpy-only, and the evaluation benchmark
    # measures the peak RSS of a process that imports it (torch alone adds about 250 MB).
    from models.bevplace import embed_images
    rows = []
    for env in envs:
        per_seq, draws = [], []
        for k, seq in enumerate(env.tests):
            desc = embed_images(model, seq.images, device, batch, progress, desc=f"eval {env.name}",
                                precision=precision, channels_last=channels_last)
            res = evaluate_sequence(desc, seq.positions, seq.times, **env.eval, draws_out=draws, bootstrap_seed=k)
            per_seq.append({"sequence": seq.name, **res})
        rows.append(environment_row(env.name, per_seq, draws))
    return rows


# ==== Scan Context: the training-free reference row ====

def scan_context_top1(desc: np.ndarray, times: np.ndarray, exclusion_s: float,
                      num_candidates: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-1 of every query by Scan Context: (idx (N,) int64, dist (N,) float64); -1 / inf when none.

    desc: (N, rings, sectors) descriptors in time order, times: (N,) seconds, sorted. The frames are added to
    an online models.scan_context.ScanContextDatabase one by one; query i searches the same prefix as
    top1_candidates (frames older than exclusion_s), ring-key candidates included.
    """
    from threadpoolctl import threadpool_limits
    from models.scan_context import ScanContextDatabase  # lazily, like the network's evaluation (torch)
    k = searchable_count(_check_times(times, len(desc)), exclusion_s)
    db = ScanContextDatabase()
    idx = np.full(len(desc), -1, dtype=np.int64)
    dist = np.full(len(desc), np.inf)
    # Each query is a (S, R*S) x (R*S, num_candidates) product: on a loaded 2-core machine a second BLAS
    # thread only waits (measured: 6.3 ms instead of 0.34 ms a query).
    with threadpool_limits(1, user_api='blas'):
        for i, sc in enumerate(desc):
            if k[i] > 0:
                idx[i], dist[i], _ = db.query(sc, int(k[i]), num_candidates)
            db.add(sc)  # k[i] <= i, so the database holds every searchable frame when queried
    return idx, dist


def evaluate_scan_context(envs, num_candidates: int) -> list[dict]:
    """evaluate_environments for Scan Context: envs whose tests carry `descriptors` (N, rings, sectors)
    (datasets.protocol.load_scan_contexts), scored by the same rules as the network's descriptors."""
    rows = []
    for env in envs:
        per_seq, draws = [], []
        for k, seq in enumerate(env.tests):
            idx, dist = scan_context_top1(seq.descriptors, seq.times, env.eval['exclusion_s'], num_candidates)
            res = score_top1(idx, dist, seq.positions, seq.times, **env.eval, distance='scan_context',
                             draws_out=draws, bootstrap_seed=k)
            per_seq.append({"sequence": seq.name, **res})
        rows.append(environment_row(env.name, per_seq, draws))
    return rows

