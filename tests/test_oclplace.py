"""OCLPlace's memory flow (methods/oclplace.py): Alg. 1 passes feed the LTM once per triplet, with full-space
scores, the end-of-environment consolidation keeps the LTM's hardest triplets within its budget, and replay
batches over STM + LTM mine K distinct negative frames; tau_hard admits exactly the harder items, and
forgetting and refreshing keep their frame schedules. Each Table III switch (hardness consolidation, memory
forgetting, loop-aware mining) changes what it must and the mechanism counters count what happened."""
import numpy as np
import pytest
import torch

from memory.hardness import triplet_hardness
from memory.long_term import ANCHOR, NEGATIVE, POSITIVE
from methods.oclplace import OCLPlace
from models.bevplace import BEVPlace
from tests.items_helpers import frame, pair
from utils.config import ConfigError, load_config


def _method(overrides=(), pairs=20):
    cfg = load_config(None, ['memory.size=100', 'ocl.batch_size=4', 'ocl.eval_batch=16', 'memory.negatives=2',
                             'methods.oclplace.pca_dim=8', 'methods.oclplace.tau_hard=-1.0', *overrides])
    model = BEVPlace(rotations=2, width=8, num_clusters=4, generator=torch.Generator().manual_seed(0))
    rng = np.random.default_rng(0)
    m = OCLPlace(model, cfg, (16, 16), torch.device('cpu'), rng)
    # pairs along a line, 20 m apart, random descriptors: every item has valid (confusable) negatives
    for k in range(pairs):
        two = []
        for j in range(2):
            z = rng.standard_normal(m.dim).astype(np.float32)
            two.append(frame(2 * k + j, x=20.0 * k + j, env=1, image=rng.integers(0, 255, (16, 16)),
                             desc=z / np.linalg.norm(z)))
        m.stm.add_pair(pair(*two))
    return m


def _keys(ltm):
    return [tuple(t) for t in ltm.items.frame_id.reshape(-1, 3).tolist()]


@pytest.mark.parametrize('hardness', [True, False])
def test_repeated_passes_store_each_triplet_once(hardness):
    m = _method([f'methods.oclplace.hardness_consolidation={str(hardness).lower()}',
                 'methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    first = len(m.ltm)
    assert first > 0 and len(set(_keys(m.ltm))) == first
    assert m.counters['ltm_inserted'] == first and m.counters['forget_passes'] == 1
    m.forget_and_consolidate()  # same STM and descriptors, exact PCA: the same triplets come back
    assert len(set(_keys(m.ltm))) == len(m.ltm) == first if hardness else len(m.ltm) >= first


def test_insertion_scores_use_full_descriptors():
    m = _method(['methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    z = m.ltm.items.desc
    full = triplet_hardness(z[ANCHOR::3], z[POSITIVE::3], z[NEGATIVE::3], m.mem['margin'])
    assert np.allclose(m.ltm.hardness, full, atol=1e-5)


@pytest.mark.parametrize('hardness', [True, False])
def test_end_of_environment_budget_and_re_embedding(hardness):
    m = _method([f'methods.oclplace.hardness_consolidation={str(hardness).lower()}',
                 'methods.oclplace.ltm_budget=5', 'methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    assert len(m.ltm) > 5
    before = m.ltm.items.desc.copy()
    m.end_env(1)
    assert len(m.ltm) == 5 and m.counters['ltm_budget_dropped'] > 0
    # random descriptors were replaced by the network's: the LTM was re-embedded in both modes
    assert not np.isin(m.ltm.items.desc[:, 0], before[:, 0]).all()


def test_forgetting_prunes_pairs_without_valid_negatives():
    # Every pair within tau_neg = 10 m of every other: no item can form a triplet, and Alg. 1 line 12
    # prunes every pair (h = -inf <= 0); nothing enters the LTM.
    m = _method(['memory.tau_neg_m=1000.0'], pairs=4)
    m.forget_and_consolidate()
    assert len(m.stm) == 0 and len(m.ltm) == 0 and m.counters['pairs_pruned'] == 4


def test_replay_batches_over_stm_and_ltm_have_distinct_negative_frames():
    # The LTM holds copies of STM frames; without frame ids most anchors' K negatives repeat a frame.
    m = _method(['memory.negatives=3', 'ocl.batch_size=16', 'methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    assert len(m.ltm) > 0
    for _ in range(5):
        batch = m.make_batch()
        assert set(batch.source) == {'stm', 'ltm'}
        fid = batch.items.frame_id
        for a, p, negs, ok in zip(batch.anchor, batch.positive, batch.negatives, batch.valid):
            assert ok.all() and len(set(fid[negs].tolist())) == 3
            assert fid[p] != fid[a] and fid[a] not in fid[negs] and fid[p] not in fid[negs]
        m.count_batch(batch)
    assert m.counters['negatives'] == 3 * m.counters['anchors'] == m.counters['anchors_with_k_negatives'] * 3


def test_current_share_anchors_the_newest_stream_pairs():
    # current_share (an extension, 0 in the paper): that share of the anchors are the newer frames of the
    # newest pairs of the stream, the rest still STM and LTM; the batch keeps ocl.batch_size anchors.
    m = _method(['ocl.batch_size=16', 'methods.oclplace.memory_forgetting=false',
                 'methods.oclplace.current_share=0.25'])
    items = m.stm.items
    for p in range(len(items) // 2):  # every STM pair, oldest first, was once the stream's newest pair
        m.recent.append(items.take([2 * p, 2 * p + 1]))
    m.forget_and_consolidate()
    batch = m.make_batch()
    current = batch.source == 'current'
    assert current.sum() == 4 and (batch.source == 'ltm').sum() == 8 and len(batch) == 16
    newest = m.recent.items().frame_id[0::2][-4:]  # the newer frame of each of the 4 newest pairs
    assert sorted(batch.items.frame_id[batch.anchor[current]].tolist()) == sorted(newest.tolist())


def test_current_share_off_is_the_paper_batch():
    m = _method(['ocl.batch_size=16'])  # default 0: the newest pairs are known but never anchors
    m.recent.append(m.stm.items.take([0, 1]))
    m.forget_and_consolidate()
    assert set(m.make_batch().source) == {'stm', 'ltm'}


def test_shares_above_one_batch_are_a_config_error():
    cfg = load_config(None, ['methods.oclplace.ltm_share=0.6', 'methods.oclplace.current_share=0.5'])
    with pytest.raises(ConfigError, match='current_share'):
        OCLPlace.check_config(cfg)


def test_tau_hard_admits_exactly_the_items_above_it():
    """Alg. 1 line 13: a triplet goes to the LTM when its anchor's hardness (PCA space) exceeds tau_hard;
    at one item's own hardness, the harder items pass, and exactly those (not that item, nor the easier ones)."""
    m = _method(['methods.oclplace.memory_forgetting=false'])
    m.hp['tau_hard'], above, judged = _median_tau_hard(m)
    m.forget_and_consolidate()
    assert 0 < len(above) < len(judged)
    assert set(m.ltm.items.frame_id[ANCHOR::3].tolist()) == above and len(m.ltm) == len(above)


def _median_tau_hard(m):
    """tau_hard at the median item hardness of m's STM: the rule then admits about half the judged items.
    Returns (tau, frame ids of the anchors it admits, frame ids of every judged item)."""
    from memory.hardness import forgetting_step
    items = m.stm.items
    h = forgetting_step(items.desc, items.positions, items.env, m.mem['margin'], m.mem['tau_neg_m'],
                        m.hp['pca_dim']).item_hardness
    judged = np.flatnonzero(np.isfinite(h))
    tau = float(np.sort(h[judged])[len(judged) // 2])
    return tau, set(items.frame_id[judged[h[judged] > tau]].tolist()), set(items.frame_id[judged].tolist())


def test_hardness_consolidation_off_stores_as_many_triplets_drawn_uniformly():
    """Table III's ablation: the LTM gets as many triplets as the hardness rule would choose, but other ones,
    drawn among the items that can form a triplet, and scored at random rather than by Eq. 11."""
    on = _method(['methods.oclplace.memory_forgetting=false'])
    off = _method(['methods.oclplace.memory_forgetting=false', 'methods.oclplace.hardness_consolidation=false'])
    tau, hard, judged = _median_tau_hard(on)
    on.hp['tau_hard'] = off.hp['tau_hard'] = tau
    on.forget_and_consolidate()
    off.forget_and_consolidate()
    drawn = set(off.ltm.items.frame_id[ANCHOR::3].tolist())
    assert set(on.ltm.items.frame_id[ANCHOR::3].tolist()) == hard
    assert len(off.ltm) == len(hard) and drawn <= judged and drawn != hard
    z = off.ltm.items.desc
    eq11 = triplet_hardness(z[ANCHOR::3], z[POSITIVE::3], z[NEGATIVE::3], off.mem['margin'])
    assert not np.allclose(off.ltm.hardness, eq11) and ((off.ltm.hardness >= 0) & (off.ltm.hardness < 1)).all()


@pytest.mark.parametrize('hardness', [True, False])
def test_end_of_environment_keeps_the_hardest_triplets_unless_ablated(hardness):
    """After re-embedding, the full method keeps the budget's hardest triplets (one unit here); the ablation
    keeps a uniformly random subset of the same size."""
    m = _method([f'methods.oclplace.hardness_consolidation={str(hardness).lower()}',
                 'methods.oclplace.ltm_budget=5', 'methods.oclplace.memory_forgetting=false'])
    m.forget_and_consolidate()
    z = m.embed(np.asarray(m.ltm.items.images))  # what end_env's re-embedding will compute
    h = triplet_hardness(z[ANCHOR::3], z[POSITIVE::3], z[NEGATIVE::3], m.mem['margin'])
    keys = np.asarray(_keys(m.ltm))
    hardest = {tuple(k) for k in keys[np.argsort(-h, kind='stable')[:5]].tolist()}
    m.end_env(1)
    assert len(m.ltm) == 5 and (set(_keys(m.ltm)) == hardest) == hardness


def test_memory_forgetting_off_prunes_nothing():
    """The same STM as test_forgetting_prunes_pairs_without_valid_negatives, with the switch off: the pass
    still scores every item, but the STM keeps all its pairs."""
    m = _method(['memory.tau_neg_m=1000.0', 'methods.oclplace.memory_forgetting=false'], pairs=4)
    m.forget_and_consolidate()
    assert len(m.stm) == 8 and m.counters['pairs_pruned'] == 0 and m.counters['forget_passes'] == 1


def _revisited(overrides):
    """_method's 20 pairs plus 10 pairs that revisit the first 10 places 0.5 m aside, 1000 s later (beyond
    gamma_s): loop-aware mining has loop positives to find."""
    m = _method(['methods.oclplace.memory_forgetting=false', 'ocl.batch_size=16', *overrides])
    rng = np.random.default_rng(1)
    for k in range(10):
        two = []
        for j in range(2):
            z = rng.standard_normal(m.dim).astype(np.float32)
            two.append(frame(100 + 2 * k + j, x=20.0 * k + j + 0.5, env=1, time=1000.0 + 2 * k + j,
                             image=rng.integers(0, 255, (16, 16)), desc=z / np.linalg.norm(z)))
        m.stm.add_pair(pair(*two))
    m.forget_and_consolidate()
    return m


@pytest.mark.parametrize('loop_aware', [True, False])
def test_loop_aware_mining_switch_and_the_positives_counters(loop_aware):
    """On: some positives are loop-closure candidates (Eq. 15-16); off (Table III rows without it): every
    positive is the anchor's stored partner. The positives_* counters count the batches' branches."""
    from memory.mining import BRANCH_LOOP, BRANCH_NAMES, BRANCH_PARTNER
    m = _revisited([f'methods.oclplace.loop_aware_mining={str(loop_aware).lower()}'])
    branches = []
    for _ in range(5):
        batch = m.make_batch()
        assert set(batch.source) == {'stm', 'ltm'}
        m.count_batch(batch)
        branches.append(batch.branch)
        if not loop_aware:
            assert (batch.items.partner[batch.anchor] == batch.positive).all()
    branches = np.concatenate(branches)
    assert (branches == BRANCH_LOOP).any() == loop_aware
    assert loop_aware or (branches == BRANCH_PARTNER).all()
    for code, name in enumerate(BRANCH_NAMES[1:], start=1):
        assert m.counters[f'positives_{name}'] == np.count_nonzero(branches == code)
    assert m.counters['anchors'] == len(branches)
