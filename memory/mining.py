"""Loop-aware positive selection and hard-negative mining over memory items (paper Sec. IV-C.2, Eq. 14-16).

Both functions work on any flat pool of n items (STM items, `LongTermMemory.items()`, or their union):
positions (n, 3) m, times (n,) s, env (n,) int, and, for negatives, cached descriptors (n, D): an array, or
a `memory.rows.RowStack` of the memories' descriptor arrays. Items of
different environments are infinitely far apart: never positives, always valid negatives.
"""
from __future__ import annotations

import numpy as np

from memory.hardness import feature_sq_dists, position_sq_dists
from memory.rows import RowStack

# Which rule of Eq. 16 chose each positive (int8 codes returned by select_positives).
BRANCH_NONE = 0  # C+(i) is empty: no positive, pos = -1
BRANCH_LOOP = 1  # nearest loop-closure candidate in L(i), time gap >= gamma_s
BRANCH_PARTNER = 2  # the stored partner i ^ 1
BRANCH_NEAREST = 3  # nearest spatial candidate in C+(i)
BRANCH_NAMES = ("none", "loop", "partner", "nearest")


def select_positives(anchor_idx: np.ndarray, positions: np.ndarray, times: np.ndarray, env: np.ndarray,
                     partner: np.ndarray, tau_pos_m: float, gamma_s: float,
                     loop_aware: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Positive item for each anchor (Eq. 14-16): returns pos int64 (B,) (-1: none) and branch int8 (B,).

    anchor_idx (B,) item indices; partner (n,) each item's stored pair partner, -1 when it has none.
    C+(i) = {j != i, same env, |p_i - p_j|^2 <= tau_pos_m^2}; L(i) = {j in C+(i) : |t_j - t_i| >= gamma_s}.
    The positive is argmin_j |p_i - p_j| over L(i) if non-empty (BRANCH_LOOP), else the partner if it is in
    C+(i) (BRANCH_PARTNER), else argmin over C+(i) (BRANCH_NEAREST), else -1 (BRANCH_NONE).
    loop_aware=False is the ablation without loop-aware mining (plain pair replay): the positive is the
    stored partner whenever there is one (BRANCH_PARTNER), else -1 (BRANCH_NONE).
    """
    anchor_idx = np.asarray(anchor_idx, dtype=np.int64)
    partner = np.asarray(partner, dtype=np.int64)
    n = len(positions)
    if np.shape(times) != (n,) or np.shape(env) != (n,) or partner.shape != (n,):
        raise ValueError(f"select_positives: positions (n, 3), times, env and partner (n,) disagree: "
                         f"{np.shape(positions)}, {np.shape(times)}, {np.shape(env)}, {partner.shape}")
    if anchor_idx.size and (anchor_idx.min() < 0 or anchor_idx.max() >= n):
        raise ValueError(f"select_positives: anchor_idx must lie in [0, {n})")
    anchor_partner = partner[anchor_idx]  # (B,)
    if not loop_aware or anchor_idx.size == 0:
        has = anchor_partner >= 0
        return np.where(has, anchor_partner, -1), np.where(has, BRANCH_PARTNER, BRANCH_NONE).astype(np.int8)

    rows = np.arange(len(anchor_idx))
    d_pos = position_sq_dists(positions[anchor_idx], env[anchor_idx], positions, env)  # (B, n) m^2
    d_pos[rows, anchor_idx] = np.inf  # j != i
    in_c = d_pos <= tau_pos_m ** 2  # C+(i), Eq. 14
    in_loop = in_c & (np.abs(np.subtract.outer(times[anchor_idx], times)) >= gamma_s)  # L(i), Eq. 15

    has_loop = in_loop.any(axis=1)
    has_c = in_c.any(axis=1)
    partner_ok = (anchor_partner >= 0) & in_c[rows, np.maximum(anchor_partner, 0)]
    loop_best = np.where(in_loop, d_pos, np.inf).argmin(axis=1)
    nearest = d_pos.argmin(axis=1)  # lies outside C+ only where has_c is False, and is then unused

    pos = np.select([has_loop, partner_ok, has_c], [loop_best, anchor_partner, nearest], default=-1)
    branch = np.select([has_loop, partner_ok, has_c], [BRANCH_LOOP, BRANCH_PARTNER, BRANCH_NEAREST],
                       default=BRANCH_NONE)
    return pos.astype(np.int64), branch.astype(np.int8)


def mine_negatives(anchor_idx: np.ndarray, pos_idx: np.ndarray, desc: np.ndarray, positions: np.ndarray,
                   env: np.ndarray, tau_neg_m: float, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k hardest valid negatives per anchor: returns neg int64 (B, k) and valid bool (B, k).

    Valid negatives of anchor i: every item except i, its positive pos_idx[i] (-1: none) and same-environment
    items within tau_neg_m (|p_i - p_j|^2 <= tau_neg_m^2). They are ranked by squared L2 distance of the
    cached descriptors desc (n, D), closest first. Rows with fewer than k valid negatives are padded with
    neg = -1, valid = False; mask the loss with `valid`.
    """
    anchor_idx = np.asarray(anchor_idx, dtype=np.int64)
    pos_idx = np.asarray(pos_idx, dtype=np.int64)
    n = len(desc)
    if k < 1:
        raise ValueError(f"mine_negatives: k must be >= 1, got {k}")
    if pos_idx.shape != anchor_idx.shape or np.shape(positions) != (n, 3) or np.shape(env) != (n,):
        raise ValueError(f"mine_negatives: need anchor_idx and pos_idx (B,), desc (n, D), positions (n, 3), "
                         f"env (n,), got {anchor_idx.shape}, {pos_idx.shape}, {np.shape(desc)}, "
                         f"{np.shape(positions)}, {np.shape(env)}")
    if anchor_idx.size and (anchor_idx.min() < 0 or anchor_idx.max() >= n or pos_idx.max() >= n):
        raise ValueError(f"mine_negatives: anchor_idx and pos_idx must lie in [0, {n}) (pos_idx may be -1)")
    rows = np.arange(len(anchor_idx))
    neg = np.full((len(anchor_idx), k), -1, dtype=np.int64)
    valid = np.zeros((len(anchor_idx), k), dtype=bool)
    if n == 0 or len(anchor_idx) == 0:
        return neg, valid

    query = desc[anchor_idx]  # (B, D)
    blocks = desc.parts if isinstance(desc, RowStack) else [desc]  # a pool's STM and LTM, never copied
    d_feat = np.concatenate([feature_sq_dists(query, b) for b in blocks], axis=1).astype(np.float64)  # (B, n)
    is_neg = position_sq_dists(positions[anchor_idx], env[anchor_idx], positions, env) > tau_neg_m ** 2
    is_neg[rows, anchor_idx] = False
    has_pos = pos_idx >= 0
    is_neg[rows[has_pos], pos_idx[has_pos]] = False
    d_feat[~is_neg] = np.inf

    k_eff = min(k, n)
    top = np.argpartition(d_feat, k_eff - 1, axis=1)[:, :k_eff]  # (B, k_eff), unordered
    top = np.take_along_axis(top, np.argsort(np.take_along_axis(d_feat, top, axis=1), axis=1), axis=1)
    ok = np.isfinite(np.take_along_axis(d_feat, top, axis=1))
    neg[:, :k_eff] = np.where(ok, top, -1)
    valid[:, :k_eff] = ok
    return neg, valid
