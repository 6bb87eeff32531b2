"""Hardness scores and the STM forgetting step (paper Sec. IV-B.2, Eq. 7-12, Algorithm 1; Sec. IV-C.1).

Items are the flattened STM: 2N frames, item i paired with i ^ 1. Positions of different environments live
in different coordinate frames, so items of different environments are treated as infinitely far apart:
never within a radius, always valid negatives.

PCA route (Eq. 7). The exact projection needs the 2N x 2N Gram matrix of the centred descriptors plus its
eigendecomposition: at 2N = 1000, D = 8192 that is 16 GFLOP, about 270 ms on the project's 2-core CPU.
`pca_project` instead uses the randomized range finder with subspace iteration (Halko, Martinsson & Tropp
2011, Alg. 4.4, re-orthonormalising only the short side): l = D' + oversample Gaussian probes drawn from the
injected rng, `power_iters` subspace iterations, then an exact eigendecomposition of an l x l matrix. Each
pass over the data is one (2N x D) x (D x l) product; one power iteration makes four passes (2.4 GFLOP).
The result is exact whenever D' + oversample >= min(2N, D), which covers every small case (and the tests).
Fewer power iterations are faster but capture less of the top-D' variance, and the forgetting decisions
(signs of h) are sensitive to that; see `power_iters` in `forgetting_step`.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
from scipy.spatial.distance import cdist


def pca_project(z: np.ndarray, d_out: int, rng: np.random.Generator, oversample: int = 10,
                power_iters: int = 1, rtol: float = 1e-5) -> np.ndarray:
    """Centred PCA coordinates (n, d') float32 of descriptors `z` (n, D), d' = min(d_out, numerical rank).

    Directions whose singular value is <= rtol * ||z||_F (Frobenius norm of the raw input) count as rank
    deficiency, so identical descriptors or n < 2 give d' = 0: an (n, 0) array, whose pairwise distances are
    all zero. Coordinates are Zc V (Zc = z - mean, V the top right singular vectors), so squared distances
    between rows equal those of the projected descriptors.
    """
    z = np.asarray(z, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"pca_project: z must be (n, D), got shape {z.shape}")
    if d_out < 1 or oversample < 0 or power_iters < 0:
        raise ValueError(f"pca_project: need d_out >= 1, oversample >= 0, power_iters >= 0, "
                         f"got {d_out}, {oversample}, {power_iters}")
    n, dim = z.shape
    n_probe = min(d_out + oversample, n, dim)
    if n < 2 or n_probe == 0:
        return np.zeros((n, 0), dtype=np.float32)
    mean = z.mean(axis=0)  # (D,)

    # Products with the centred matrix without materialising it (saves one pass and 2N*D floats).
    def zc_times(x: np.ndarray) -> np.ndarray:  # Zc @ x: (n, D) @ (D, l) -> (n, l)
        return z @ x - (mean @ x)[None, :]

    def yt_zc(y: np.ndarray) -> np.ndarray:  # y.T @ Zc: (l, n) @ (n, D) -> (l, D)
        return y.T @ z - np.outer(y.sum(axis=0), mean)

    def orthonormal_basis(y: np.ndarray) -> np.ndarray:  # (n, l); LAPACK is 2x faster on Fortran order
        return scipy.linalg.qr(np.asfortranarray(y), mode="economic", overwrite_a=True, check_finite=False)[0]

    q = orthonormal_basis(zc_times(rng.standard_normal((dim, n_probe), dtype=np.float32)))  # (n, l)
    for _ in range(power_iters):
        # Re-orthonormalise only on the short side: a QR of the (D, l) factor would cost as much as a pass.
        q = orthonormal_basis(zc_times(yt_zc(q).T))
    b = yt_zc(q).astype(np.float64)  # (l, D) = Q^T Zc, so Zc ~= Q B
    eigval, eigvec = np.linalg.eigh(b @ b.T)  # B B^T = U S^2 U^T, ascending; float64 keeps small S^2
    sing = np.sqrt(np.maximum(eigval[::-1], 0.0))
    eigvec = eigvec[:, ::-1]
    rank = int(np.count_nonzero(sing > rtol * float(np.linalg.norm(z))))
    keep = min(d_out, rank)
    return ((q @ eigvec[:, :keep]) * sing[:keep]).astype(np.float32)  # Q U S = Zc V


def feature_sq_dists(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared L2 distances (n, m) between rows of a (n, d) and b (m, d), clamped at 0.

    Computed in the inputs' precision (float32 for raw 8192-D descriptors, where a float64 copy would cost
    more than the product); pass float64 where exact values matter.
    """
    dtype = np.result_type(a, b, np.float32)
    a = np.asarray(a, dtype=dtype)
    b = np.asarray(b, dtype=dtype)
    d = (a * a).sum(axis=1)[:, None] + (b * b).sum(axis=1)[None, :] - 2 * (a @ b.T)
    return np.maximum(d, 0)


def position_sq_dists(pos_a: np.ndarray, env_a: np.ndarray, pos_b: np.ndarray,
                      env_b: np.ndarray) -> np.ndarray:
    """Squared distances float64 (n, m) m^2 between positions (n, 3) and (m, 3); +inf across environments.

    Computed from coordinate differences (scipy cdist, no |p|^2 expansion), so large map coordinates
    (UTM, ~1e6 m) lose no precision.
    """
    pos_a = np.asarray(pos_a, dtype=np.float64).reshape(-1, 3)
    pos_b = np.asarray(pos_b, dtype=np.float64).reshape(-1, 3)
    d = cdist(pos_a, pos_b, "sqeuclidean")
    d[np.not_equal.outer(np.asarray(env_a), np.asarray(env_b))] = np.inf
    return d


def hardness(z: np.ndarray, positions: np.ndarray, env: np.ndarray, margin: float,
             tau_neg_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per-item hardness (Eq. 8-12) and hardest valid negative of the flattened STM.

    z (2N, D') descriptors (PCA space in Algorithm 1), positions (2N, 3) m, env (2N,) int; item i's positive
    is i ^ 1. Valid negatives of i: items j with (D_p)_ij > tau_neg_m^2 (Eq. 9; other environments always),
    never i's own partner. h_i = margin + (D_f)_{i,i^1} - min_j (D_f)_ij over valid j, which is the row max
    of S (Eq. 11-12) without building S. Returns h float64 (2N,) and hardest_neg int64 (2N,): argmin j, or
    -1 with h_i = -inf when i has no valid negative.
    """
    z = np.asarray(z)
    n = len(z)
    if n % 2 or np.shape(positions) != (n, 3) or np.shape(env) != (n,):
        raise ValueError(f"hardness: need an even number of items with z (2N, D'), positions (2N, 3), "
                         f"env (2N,), got {z.shape}, {np.shape(positions)}, {np.shape(env)}")
    if tau_neg_m < 0:
        raise ValueError(f"hardness: tau_neg_m must be >= 0, got {tau_neg_m}")
    items = np.arange(n)
    partner = items ^ 1
    z64 = z.astype(np.float64)  # (2N, D'), D' small after PCA: float64 costs little
    d_feat = feature_sq_dists(z64, z64)  # D_f (2N, 2N)
    d_pos = d_feat[items, partner]  # (2N,)
    is_neg = position_sq_dists(positions, env, positions, env) > tau_neg_m ** 2  # Eq. 9; excludes i itself
    is_neg[items, partner] = False
    d_neg = np.where(is_neg, d_feat, np.inf)  # Eq. 10
    hardest = d_neg.argmin(axis=1) if n else np.zeros(0, dtype=np.int64)
    closest = d_neg[items, hardest]
    h = margin + d_pos - closest  # -inf where closest is +inf
    hardest = np.where(np.isfinite(closest), hardest, -1).astype(np.int64)
    return h, hardest


def pair_hardness(h: np.ndarray) -> np.ndarray:
    """Pair-level hardness (N,): the larger score of the pair's two items (Sec. IV-B.2, forgetting rule)."""
    h = np.asarray(h)
    if h.ndim != 1 or len(h) % 2:
        raise ValueError(f"pair_hardness: h must be (2N,), got shape {h.shape}")
    return h.reshape(-1, 2).max(axis=1)


class ForgettingResult(NamedTuple):
    """Outcome of one forgetting step over 2N items / N pairs (indices refer to the STM before pruning)."""

    prune_pairs: np.ndarray  # (P,) int64 pair indices to remove from the STM
    anchors: np.ndarray  # (T,) int64 items i with h_i > tau_hard
    positives: np.ndarray  # (T,) int64 their partners i ^ 1
    negatives: np.ndarray  # (T,) int64 their hardest valid negatives j*_i
    triplet_hardness: np.ndarray  # (T,) float64 h_i of those anchors
    item_hardness: np.ndarray  # (2N,) float64 h
    pair_hardness: np.ndarray  # (N,) float64


def forgetting_step(desc: np.ndarray, positions: np.ndarray, env: np.ndarray, rng: np.random.Generator,
                    margin: float, tau_neg_m: float, tau_hard: float, pca_dim: int,
                    power_iters: int = 1) -> ForgettingResult:
    """Algorithm 1: PCA (Eq. 7), hardness (Eq. 8-12), pairs to forget, hard triplets for the LTM.

    desc (2N, D) cached STM descriptors, positions (2N, 3) m, env (2N,). A pair is pruned when its hardness
    is finite and <= 0 (line 12). A pair whose items have no valid negative (h = -inf for both) cannot be
    judged and is kept; a pair with one judged item is judged by that item alone. Hard triplets are
    (i, i ^ 1, j*_i) for every item with h_i > tau_hard (line 13; with tau_hard >= 0 their pairs are kept).
    Copy the triplets out of the STM (`ShortTermMemory.frames`) before `remove_pairs`, which re-indexes.
    """
    projected = pca_project(desc, pca_dim, rng, power_iters=power_iters)
    h, hardest = hardness(projected, positions, env, margin, tau_neg_m)
    per_pair = pair_hardness(h)
    prune = np.flatnonzero(np.isfinite(per_pair) & (per_pair <= 0.0))
    anchors = np.flatnonzero(h > tau_hard)
    return ForgettingResult(prune_pairs=prune, anchors=anchors, positives=anchors ^ 1,
                            negatives=hardest[anchors], triplet_hardness=h[anchors], item_hardness=h,
                            pair_hardness=per_pair)
