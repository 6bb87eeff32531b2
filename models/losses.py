"""Lazy triplet loss (paper Sec. IV-D, Eq. 17; the official BEVPlace++ training code, zjuluolun/BEVPlace2).

L_q = max_j [margin + |z_q - z_p|_2 - |z_q - z_nj|_2]_+ with plain (non-squared) L2 distances, averaged over
the batch. Unlike PointNetVLAD's lazy triplet, distances are not squared.
"""
from __future__ import annotations

import torch


def _l2(diff: torch.Tensor) -> torch.Tensor:
    """|diff|_2 over the last dim with a finite gradient at 0 (d sqrt(s)/ds is infinite at s = 0)."""
    sq = (diff * diff).sum(-1)
    nonzero = sq > 0
    return torch.where(nonzero, torch.sqrt(torch.where(nonzero, sq, torch.ones_like(sq))), torch.zeros_like(sq))


def lazy_triplet_loss(q: torch.Tensor, p: torch.Tensor, n: torch.Tensor, margin: float = 0.3,
                      neg_mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean over the batch of max_j [margin + |q-p| - |q-n_j|]_+ (Eq. 17).

    q, p: (B, D) query and positive descriptors; n: (B, K, D) negatives; neg_mask: (B, K) bool, True where
    n[b, j] is a valid negative (rows may have fewer than K). A row without a valid negative contributes 0.
    """
    if q.ndim != 2 or p.shape != q.shape or n.ndim != 3 or n.shape[0] != q.shape[0] or n.shape[2] != q.shape[1]:
        raise ValueError(f'expected q, p (B, D) and n (B, K, D), got {tuple(q.shape)}, {tuple(p.shape)}, '
                         f'{tuple(n.shape)}')
    if q.shape[0] == 0 or n.shape[1] == 0:
        raise ValueError(f'need B >= 1 queries and K >= 1 negatives, got B={q.shape[0]}, K={n.shape[1]}')
    if neg_mask is not None and (neg_mask.shape != n.shape[:2] or neg_mask.dtype != torch.bool):
        raise ValueError(f'neg_mask must be (B, K) = {tuple(n.shape[:2])} bool, got '
                         f'{tuple(neg_mask.shape)} {neg_mask.dtype}')
    d_pos = _l2(q - p)                                             # (B,)
    d_neg = _l2(q[:, None, :] - n)                                 # (B, K)
    hinge = (margin + d_pos[:, None] - d_neg).clamp_min(0.0)       # (B, K)
    if neg_mask is not None:
        hinge = hinge.masked_fill(~neg_mask, 0.0)  # hinge >= 0, so 0 never beats a valid negative's term
    return hinge.max(dim=1).values.mean()


@torch.no_grad()
def active_share(q: torch.Tensor, p: torch.Tensor, n: torch.Tensor, margin: float = 0.3) -> float:
    """Share of the batch's triplets with a non-zero lazy triplet loss (the only ones with a gradient); shapes as
    lazy_triplet_loss, without a mask. Logged beside the loss, which averages over all triplets."""
    hinge = margin + _l2(q - p)[:, None] - _l2(q[:, None, :] - n)  # (B, K)
    return float((hinge.max(dim=1).values > 0).float().mean())
