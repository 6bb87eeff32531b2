"""Hardness scores and the STM forgetting step (paper Sec. IV-B.2, Eq. 7-12, Algorithm 1; Sec. IV-C.1).

Items are the flattened STM: 2N frames, item i paired with i ^ 1. Positions of different environments live
in different coordinate frames, so items of different environments are treated as infinitely far apart:
never within a radius, always valid negatives.

PCA (Eq. 7) is exact: the top-D' eigenvectors of the smaller of the Gram matrix Zc Zc^T (2N x 2N) and the
covariance Zc^T Zc (D x D), from LAPACK's symmetric eigensolver restricted to those D' (MRRR, `syevr`). A
randomized range finder is 5x faster at 2N = 500, D = 8192, but the forgetting decisions are sensitive to it:
the singular values around the cut are nearly equal on real descriptors (sigma_64 / sigma_65 = 1.009 on
KITTI BEVs), and one power iteration gave the exact pruning set in 5 of 12 random memories and the exact
triplet set in 2 of 12. Measured on the project's 2-core CPU, one BLAS thread: 2N = 1000, D = 8192 about
0.3 s for the Gram product and 0.3 s for the eigenvectors, once every `forget_every` frames.

One formula scores a triplet everywhere (`triplet_hardness`): in the PCA space during a forgetting pass
(Alg. 1), on the full descriptors when a triplet enters the LTM and when the LTM is consolidated.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.linalg
from scipy.spatial.distance import cdist


def pca_project(z: np.ndarray, d_out: int, rtol: float = 1e-5, rel_tol: float = 1e-3) -> np.ndarray:
    """Centred PCA coordinates (n, d') float32 of descriptors `z` (n, D), d' = min(d_out, numerical rank).

    Coordinates are Zc V (Zc = z - mean, V the top-d' right singular vectors), so squared distances between
    rows equal those of the descriptors projected onto the top-d' principal subspace. The products run in
    float32 (the descriptors' precision), the eigensolver in float64. Rank deficiency: a direction counts
    only if its singular value exceeds rtol * ||z||_F (Frobenius norm of the raw input; identical descriptors
    or n < 2 give d' = 0, an (n, 0) array whose pairwise distances are all zero) and rel_tol times the
    largest one (a float32 Gram matrix resolves singular values down to ~sqrt(eps) of the largest; a
    direction below 1e-3 of it carries < 1e-6 of its variance).
    """
    z = np.asarray(z, dtype=np.float32)
    if z.ndim != 2:
        raise ValueError(f"pca_project: z must be (n, D), got shape {z.shape}")
    if d_out < 1:
        raise ValueError(f"pca_project: need d_out >= 1, got {d_out}")
    n, dim = z.shape
    if n < 2 or dim == 0:
        return np.zeros((n, 0), dtype=np.float32)
    zc = z - z.mean(axis=0)  # (n, D)
    gram_side = n <= dim  # eigendecompose the smaller square matrix
    square = (zc @ zc.T if gram_side else zc.T @ zc).astype(np.float64)  # (m, m), m = min(n, D)
    m = len(square)
    k = min(d_out, m)
    eigval, eigvec = scipy.linalg.eigh(square, subset_by_index=[m - k, m - 1], driver="evr", check_finite=False)
    eigval, eigvec = eigval[::-1], eigvec[:, ::-1]  # descending
    sing = np.sqrt(np.maximum(eigval, 0.0))
    keep = int(np.count_nonzero((sing > rtol * float(np.linalg.norm(z))) & (sing > rel_tol * sing[0])))
    if gram_side:  # Zc Zc^T = U S^2 U^T and Zc V = U S
        return (eigvec[:, :keep] * sing[:keep]).astype(np.float32)
    return (zc @ eigvec[:, :keep].astype(np.float32)).astype(np.float32)  # Zc^T Zc = V S^2 V^T


def triplet_hardness(z_a: np.ndarray, z_p: np.ndarray, z_n: np.ndarray, margin: float) -> np.ndarray:
    """h = margin + |z_a - z_p|^2 - |z_a - z_n|^2 (Eq. 11 for one negative) per row of (T, D) descriptors,
    float64 (T,). Positive: the negative is closer than the positive plus the margin (a hard triplet)."""
    z_a, z_p, z_n = (np.asarray(x, dtype=np.float64) for x in (z_a, z_p, z_n))
    return margin + ((z_a - z_p) ** 2).sum(axis=1) - ((z_a - z_n) ** 2).sum(axis=1)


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
             tau_neg_m: float, frame_id: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-item hardness (Eq. 8-12) and hardest valid negative of the flattened STM.

    z (2N, D') descriptors (PCA space in Algorithm 1), positions (2N, 3) m, env (2N,) int; item i's positive
    is i ^ 1. Valid negatives of i: items j with (D_p)_ij > tau_neg_m^2 (Eq. 9; other environments always),
    never i's own partner. With frame_id (2N,) the rule holds per frame, as in negative mining
    (memory.mining.mine_negatives): no copy of a frame is a negative of i when any copy lies within tau_neg_m,
    or is i or its partner. Copies of one frame share its position in the online protocol (a frame is the
    positive of one pair and the query of the next), so there it changes nothing; the SLAM detector places a
    loop match at the query's drifted odometry position, far from the match's first-visit copy.
    h_i = margin + (D_f)_{i,i^1} - min_j (D_f)_ij over valid j, which is the row max of S (Eq. 11-12)
    without building S. Returns h float64 (2N,) and hardest_neg int64 (2N,): argmin j, or -1 with
    h_i = -inf when i has no valid negative.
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
    is_neg = position_sq_dists(positions, env, positions, env) > tau_neg_m ** 2  # Eq. 9; excludes i itself
    is_neg[items, partner] = False
    if frame_id is not None and n:
        group = np.unique(np.asarray(frame_id), return_inverse=True)[1].reshape(-1)  # (2N,) frame of each item
        order = np.argsort(group, kind='stable')
        starts = np.flatnonzero(np.r_[True, np.diff(group[order]) != 0])
        blocked = np.logical_or.reduceat(~is_neg[:, order], starts, axis=1)  # (2N, G): some copy is no negative
        is_neg &= ~blocked[:, group]
    d_neg = np.where(is_neg, feature_sq_dists(z64, z64), np.inf)  # Eq. 10 (D_f masked)
    hardest = d_neg.argmin(axis=1) if n else np.zeros(0, dtype=np.int64)
    found = np.isfinite(d_neg[items, hardest])
    h = np.full(n, -np.inf)  # no valid negative: the row max of S is -inf
    h[found] = triplet_hardness(z64[found], z64[partner[found]], z64[hardest[found]], margin)
    return h, np.where(found, hardest, -1).astype(np.int64)


def pair_hardness(h: np.ndarray) -> np.ndarray:
    """Pair-level hardness (N,): the larger score of the pair's two items (Sec. IV-B.2, forgetting rule)."""
    h = np.asarray(h)
    if h.ndim != 1 or len(h) % 2:
        raise ValueError(f"pair_hardness: h must be (2N,), got shape {h.shape}")
    return h.reshape(-1, 2).max(axis=1)


class ForgettingResult(NamedTuple):
    """Outcome of one forgetting pass over 2N items / N pairs (indices refer to the STM before pruning)."""

    prune_pairs: np.ndarray  # (P,) int64 pair indices to remove from the STM (Alg. 1 line 12)
    item_hardness: np.ndarray  # (2N,) float64 h_i in the PCA space, -inf where i has no valid negative
    hardest: np.ndarray  # (2N,) int64 j*_i, the hardest valid negative of item i, -1 where none
    pair_hardness: np.ndarray  # (N,) float64


def forgetting_step(desc: np.ndarray, positions: np.ndarray, env: np.ndarray, margin: float,
                    tau_neg_m: float, pca_dim: int, frame_id: np.ndarray | None = None) -> ForgettingResult:
    """Algorithm 1 lines 5-12: exact PCA (Eq. 7), hardness (Eq. 8-12) and the pairs to forget.

    desc (2N, D) cached STM descriptors, positions (2N, 3) m, env (2N,), frame_id (2N,) (see `hardness`).
    Every pair whose hardness is <= 0
    is pruned (line 12), including a pair neither of whose items has a valid negative (h = -inf): such a pair
    cannot form a triplet, so replaying it gives no loss. The candidate hard triplets of line 13 are
    (i, i ^ 1, hardest[i]) for the items with item_hardness > tau_hard; the caller selects and copies them out
    of the STM before `ShortTermMemory.remove_pairs`, which re-indexes.
    """
    h, hardest = hardness(pca_project(desc, pca_dim), positions, env, margin, tau_neg_m, frame_id)
    per_pair = pair_hardness(h)
    return ForgettingResult(prune_pairs=np.flatnonzero(per_pair <= 0.0), item_hardness=h, hardest=hardest,
                            pair_hardness=per_pair)
