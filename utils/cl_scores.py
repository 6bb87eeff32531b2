"""Continual learning over the (T, T) matrix F1[i, j] = score on environment j after training step i
(row 0 = after offline training on environment 0): mF1 (Eq. 21), forgetting (Eq. 22 with
L_t = steps after t was learned, as Chaudhry et al. 2018 define it in words; the official A-GEM code,
facebookresearch/agem utils/utils.py compute_fgt, also takes the steps before t) and backward transfer.

In utils (the leaf of the import graph) because the record loader checks stored mF1 and F against them
(utils.records); metrics.py re-exports them beside the loop-closure metrics.
"""
from __future__ import annotations

import numpy as np


def _check_matrix(matrix: np.ndarray, min_steps: int) -> np.ndarray:
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"matrix: expected a square (T, T) array, got shape {m.shape}")
    if m.shape[0] < min_steps:
        raise ValueError(f"matrix: needs T >= {min_steps} steps, got T = {m.shape[0]}")
    if not np.all(np.isfinite(m)):
        raise ValueError("matrix: every entry must be finite (evaluate every environment at every step)")
    return m


def mean_f1(matrix: np.ndarray) -> float:
    """mF1 (Eq. 21): mean over environments of the last row, i.e. the scores after the final step.

    matrix[i, j] = score on environment j after training step i (row 0 = offline training on env 0).
    """
    return float(_check_matrix(matrix, 1)[-1].mean())


def forgetting_per_env(matrix: np.ndarray) -> np.ndarray:
    """(T-1,) forgetting of environments 0..T-2: f_j = max_{i in [j, T-2]} matrix[i, j] - matrix[T-1, j].

    Eq. 22 with L_t = {t, ..., T-1} in the paper's 1-indexed steps, i.e. rows j..T-2 here: only rows
    from the step that learned environment j up to the one before the last, so scores measured before
    j was learned are ignored and f_j < 0 when the final model beats every earlier one on j.
    Requires T >= 2.
    """
    m = _check_matrix(matrix, 2)
    t = m.shape[0]
    before_last = np.where(np.tril(np.ones((t - 1, t - 1), dtype=bool)), m[:-1, :-1], -np.inf)  # rows i >= j
    return before_last.max(axis=0) - m[-1, :-1]


def forgetting(matrix: np.ndarray) -> float:
    """F (Eq. 22): mean of forgetting_per_env over environments 0..T-2 (the last has no later step)."""
    return float(forgetting_per_env(matrix).mean())


def backward_transfer(matrix: np.ndarray) -> float:
    """BWT (Lopez-Paz & Ranzato 2017): mean over j in [0, T-2] of matrix[T-1, j] - matrix[j, j]."""
    m = _check_matrix(matrix, 2)
    return float(np.mean(m[-1, :-1] - np.diag(m)[:-1]))
