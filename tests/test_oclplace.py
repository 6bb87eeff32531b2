"""OCLPlace's memory flow (methods/oclplace.py): Alg. 1 passes feed the LTM once per triplet, with full-space
scores, and the end-of-environment consolidation keeps the LTM within its budget (ablation too)."""
import numpy as np
import pytest
import torch

from memory.short_term import Frame as MemFrame
from methods.oclplace import OCLPlace
from models.bevplace import BEVPlace
from utils.config import load_config


def _method(overrides=()):
    cfg = load_config(None, ['memory.size=100', 'ocl.batch_size=4', 'ocl.eval_batch=16', 'memory.negatives=2',
                             'methods.oclplace.pca_dim=8', 'methods.oclplace.tau_hard=-1.0', *overrides])
    model = BEVPlace(rotations=2, width=8, num_clusters=4, generator=torch.Generator().manual_seed(0))
    rng = np.random.default_rng(0)
    m = OCLPlace(model, cfg, (16, 16), torch.device('cpu'), rng)
    # 20 pairs along a line, 20 m apart, random descriptors: every item has valid (confusable) negatives
    for k in range(20):
        pair = []
        for j in range(2):
            z = rng.standard_normal(m.dim).astype(np.float32)
            pair.append(MemFrame(rng.integers(0, 255, (16, 16), dtype=np.uint8), np.array([20.0 * k + j, 0, 0]),
                                 float(2 * k + j), 1, z / np.linalg.norm(z)))
        m.stm.add_pair(*pair)
    return m


def _keys(ltm):
    return [(int(e[0]), float(t[0]), int(e[2]), float(t[2])) for e, t in zip(ltm.env, ltm.times)]


@pytest.mark.parametrize('hardness', [True, False])
def test_repeated_passes_store_each_triplet_once(hardness):
    m = _method([f'methods.oclplace.hardness_consolidation={str(hardness).lower()}',
                 'methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    first = len(m.ltm)
    assert first > 0 and len(set(_keys(m.ltm))) == first
    m.forget_and_consolidate()  # same STM and descriptors: the same triplets come back (a randomized PCA may
    assert len(set(_keys(m.ltm))) == len(m.ltm) >= first  # pick other negatives too: those are new triplets)


def test_insertion_scores_use_full_descriptors():
    m = _method(['methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    z = m.ltm.desc.astype(np.float64)
    full = m.mem['margin'] + ((z[:, 0] - z[:, 1]) ** 2).sum(1) - ((z[:, 0] - z[:, 2]) ** 2).sum(1)
    assert np.allclose(m.ltm.hardness, full, atol=1e-5)


@pytest.mark.parametrize('hardness', [True, False])
def test_end_of_environment_budget_and_re_embedding(hardness):
    m = _method([f'methods.oclplace.hardness_consolidation={str(hardness).lower()}',
                 'methods.oclplace.ltm_budget=5', 'methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    assert len(m.ltm) > 5
    before = m.ltm.desc.copy()
    m.end_env(1)
    assert len(m.ltm) == 5
    # random descriptors were replaced by the network's: the LTM was re-embedded in both modes
    assert not np.isin(m.ltm.desc[:, 0, 0], before[:, 0, 0]).all()
