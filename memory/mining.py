"""Loop-aware positive selection and hard-negative mining over memory items (paper Sec. IV-C.2, Eq. 14-16).

Both functions work on any pool of `memory.items.Items`: the STM's items, the LTM's, the newest pairs, or a
union of them (`Items.concat`, whose descriptors stay a `memory.rows.RowStack` of the memories' arrays). Items
of different environments are infinitely far apart: never positives, always valid negatives.

A pool often holds one frame several times (a frame is the query of its pair and the positive of the next;
the LTM copies frames out of the STM). Rows with equal `frame_id` are one frame: a positive is never a copy
of its anchor, and the K negatives are K distinct frames (the closest copy of each) whenever K distinct
valid frames exist, as Sec. IV-C.2 selects "the K closest" candidates.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

from memory.hardness import feature_sq_dists, position_sq_dists
from memory.items import Items
from memory.rows import RowStack

# Which rule of Eq. 16 chose each positive (int8 codes returned by select_positives; names for counters).
BRANCH_NONE = 0  # C+(i) is empty: no positive, pos = -1
BRANCH_LOOP = 1  # nearest loop-closure candidate in L(i), time gap >= gamma_s
BRANCH_PARTNER = 2  # the stored partner i ^ 1
BRANCH_NEAREST = 3  # nearest spatial candidate in C+(i)
BRANCH_NAMES = ("none", "loop", "partner", "nearest")

# loop_gate(anchor frame ids (B,), pool frame ids (n,)) -> (B, n) bool: which pairs are verified loops. The
# miner (memory.batches.mine_triplets) calls it once per batch and hands the matrix to both functions below.
LoopGate = Callable[[np.ndarray, np.ndarray], np.ndarray]


def select_positives(anchor_idx: np.ndarray, pool: Items, tau_pos_m: float, gamma_s: float,
                     loop_aware: bool = True, loops: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Positive item for each anchor (Eq. 14-16): returns pos int64 (B,) (-1: none) and branch int8 (B,).

    anchor_idx (B,) rows of `pool`. C+(i) = {j: another frame than i, same env, |p_i - p_j|^2 <= tau_pos_m^2};
    L(i) = {j in C+(i) : |t_j - t_i| >= gamma_s}. The positive is argmin_j |p_i - p_j| over L(i) if non-empty
    (BRANCH_LOOP), else the stored partner if it is in C+(i) (BRANCH_PARTNER), else argmin over C+(i)
    (BRANCH_NEAREST), else -1 (BRANCH_NONE). loop_aware=False is the ablation without loop-aware mining
    (plain pair replay): the positive is the stored partner whenever there is one, else -1.

    loops (SLAM, `loop_closure.py`: positions are odometry, which drifts): a (B, n) bool of geometrically
    verified loops between the anchors and the pool rows (a LoopGate's answer). Pairs of frames at least
    gamma_s apart in time are in C+(i) exactly when it marks them, whatever their positions say; pairs closer
    in time keep the position rule. So every loop positive is a verified loop.
    """
    anchor_idx = np.asarray(anchor_idx, dtype=np.int64)
    partner = np.asarray(pool.partner, dtype=np.int64)
    n = len(pool)
    if anchor_idx.size and (anchor_idx.min() < 0 or anchor_idx.max() >= n):
        raise ValueError(f"select_positives: anchor_idx must lie in [0, {n})")
    anchor_partner = partner[anchor_idx]  # (B,)
    if not loop_aware or anchor_idx.size == 0:
        has = anchor_partner >= 0
        return np.where(has, anchor_partner, -1), np.where(has, BRANCH_PARTNER, BRANCH_NONE).astype(np.int8)

    rows = np.arange(len(anchor_idx))
    d_pos = position_sq_dists(pool.positions[anchor_idx], pool.env[anchor_idx], pool.positions, pool.env)
    d_pos[np.equal.outer(pool.frame_id[anchor_idx], pool.frame_id)] = np.inf  # j is another frame than i
    in_c = d_pos <= tau_pos_m ** 2  # C+(i), Eq. 14
    revisit = np.abs(np.subtract.outer(pool.times[anchor_idx], pool.times)) >= gamma_s
    if loops is not None:
        in_c = np.where(revisit, loops & np.isfinite(d_pos), in_c)  # finite: same env, other frame
    in_loop = in_c & revisit  # L(i), Eq. 15

    has_loop = in_loop.any(axis=1)
    has_c = in_c.any(axis=1)
    partner_ok = (anchor_partner >= 0) & in_c[rows, np.maximum(anchor_partner, 0)]
    loop_best = np.where(in_loop, d_pos, np.inf).argmin(axis=1)
    nearest = np.where(in_c, d_pos, np.inf).argmin(axis=1)  # unused where has_c is False

    pos = np.select([has_loop, partner_ok, has_c], [loop_best, anchor_partner, nearest], default=-1)
    branch = np.select([has_loop, partner_ok, has_c], [BRANCH_LOOP, BRANCH_PARTNER, BRANCH_NEAREST],
                       default=BRANCH_NONE)
    return pos.astype(np.int64), branch.astype(np.int8)


def mine_negatives(anchor_idx: np.ndarray, pos_idx: np.ndarray, pool: Items, tau_neg_m: float,
                   k: int, loops: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The k hardest valid negatives per anchor, k distinct frames: returns neg int64 (B, k), valid bool (B, k).

    Valid negatives of anchor i: frames other than i and its positive pos_idx[i] (-1: none) none of whose
    copies is a same-environment item within tau_neg_m (|p_i - p_j|^2 <= tau_neg_m^2). Each frame is ranked by
    the squared L2 distance of its closest copy's cached descriptor (pool.desc (n, D)), closest first, and
    that copy's row is returned. Rows with fewer than k valid frames are padded with neg = -1,
    valid = False; mask the loss with `valid`.

    loops (B, n) bool (see select_positives): a frame that a verified loop joins to the anchor is never its negative,
    however far apart odometry puts the two (drift would otherwise teach the network to tell a place from
    itself).
    """
    anchor_idx = np.asarray(anchor_idx, dtype=np.int64)
    pos_idx = np.asarray(pos_idx, dtype=np.int64)
    n = len(pool)
    if k < 1:
        raise ValueError(f"mine_negatives: k must be >= 1, got {k}")
    if pos_idx.shape != anchor_idx.shape:
        raise ValueError(f"mine_negatives: anchor_idx and pos_idx must both be (B,), got {anchor_idx.shape}, "
                         f"{pos_idx.shape}")
    if anchor_idx.size and (anchor_idx.min() < 0 or anchor_idx.max() >= n or pos_idx.max() >= n):
        raise ValueError(f"mine_negatives: anchor_idx and pos_idx must lie in [0, {n}) (pos_idx may be -1)")
    b = len(anchor_idx)
    neg = np.full((b, k), -1, dtype=np.int64)
    valid = np.zeros((b, k), dtype=bool)
    if n == 0 or b == 0:
        return neg, valid

    query = pool.desc[anchor_idx]  # (B, D)
    blocks = pool.desc.parts if isinstance(pool.desc, RowStack) else [pool.desc]  # never copied
    d_feat = np.concatenate([feature_sq_dists(query, blk) for blk in blocks], axis=1).astype(np.float64)  # (B, n)
    fid = pool.frame_id
    excluded = np.equal.outer(fid[anchor_idx], fid)  # copies of the anchor
    has_pos = pos_idx >= 0
    excluded[has_pos] |= np.equal.outer(fid[pos_idx[has_pos]], fid)  # copies of the positive
    excluded |= position_sq_dists(pool.positions[anchor_idx], pool.env[anchor_idx], pool.positions,
                                  pool.env) <= tau_neg_m ** 2
    if loops is not None:
        excluded |= loops

    # One column per frame: the distance of its closest copy and that copy's row.
    frames, group = np.unique(fid, return_inverse=True)  # (G,), (n,)
    order = np.argsort(group, kind="stable")  # rows grouped by frame, in row order within a frame
    starts = np.flatnonzero(np.r_[True, np.diff(group[order]) != 0])  # (G,)
    sizes = np.diff(np.r_[starts, n])  # (G,) copies per frame
    # A frame is excluded when any copy is: a loop match placed at the query's drifted odometry position
    # (loop_closure.py) lies far from its first visit's row, which the tau_neg rule excludes.
    excluded_frame = np.logical_or.reduceat(excluded[:, order], starts, axis=1)  # (B, G)
    d_sorted = np.where(np.repeat(excluded_frame, sizes, axis=1), np.inf, d_feat[:, order])  # (B, n)
    d_frame = np.minimum.reduceat(d_sorted, starts, axis=1)  # (B, G)
    is_min = d_sorted == np.repeat(d_frame, sizes, axis=1)
    first = np.minimum.reduceat(np.where(is_min, np.arange(n), n), starts, axis=1)  # (B, G) into order
    best_row = order[np.minimum(first, n - 1)]  # (B, G) pool row of each frame's closest copy

    k_eff = min(k, len(frames))
    top = np.argpartition(d_frame, k_eff - 1, axis=1)[:, :k_eff]  # (B, k_eff) frame columns, unordered
    top = np.take_along_axis(top, np.argsort(np.take_along_axis(d_frame, top, axis=1), axis=1), axis=1)
    ok = np.isfinite(np.take_along_axis(d_frame, top, axis=1))
    neg[:, :k_eff] = np.where(ok, np.take_along_axis(best_row, top, axis=1), -1)
    valid[:, :k_eff] = ok
    return neg, valid
