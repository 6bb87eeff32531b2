"""Long-term memory: per-environment units, replace-if-harder, budgeted balanced consolidation, state."""
import numpy as np
import pytest

from memory.long_term import ANCHOR, NEGATIVE, POSITIVE, LongTermMemory, budget_keep
from memory.items import Items
from tests.items_helpers import frame, make_items, pair


def triplets(ids, env, neg_env=None, first_id: int = 0) -> Items:
    """Triplets (3T rows) tagged by the positive's pixel `ids`; anchor and negative pixels are 0. A frame's
    1-D descriptor and x position are its pixel; frame ids first_id, first_id + 1, ..."""
    ids = np.asarray(ids)
    t = len(ids)
    env = np.broadcast_to(np.asarray(env), (t,))
    neg_env = env if neg_env is None else np.broadcast_to(np.asarray(neg_env), (t,))
    values = np.stack([np.zeros(t), ids, np.zeros(t)], axis=1).ravel()
    return make_items(values, desc=values[:, None], times=values, env=np.stack([env, env, neg_env], 1).ravel(),
                      images=values.reshape(-1, 1, 1), frame_id=first_id + np.arange(3 * t))


def pixel_embed(images: np.ndarray) -> np.ndarray:
    """(n, 1, 1) uint8 -> (n, 1) float32: a frame's descriptor is its pixel value."""
    return images.reshape(len(images), -1).astype(np.float32)


def stored_ids(ltm: LongTermMemory) -> list[int]:
    return sorted(ltm.items.images[POSITIVE::3, 0, 0].tolist())


def test_full_unit_replaces_its_weakest_triplet_only_with_a_harder_one():
    ltm = LongTermMemory(2, (1, 1), 1, np.random.default_rng(0))
    ltm.add(triplets([10, 30], env=0), hardness=[1.0, 3.0])
    ltm.add(triplets([20], env=0), hardness=[2.0])
    assert stored_ids(ltm) == [20, 30] and len(ltm) == 2
    ltm.add(triplets([5], env=0), hardness=[0.5])  # weaker than everything stored
    ltm.add(triplets([21], env=0), hardness=[2.0])  # a tie keeps the stored triplet
    assert stored_ids(ltm) == [20, 30]
    ltm.add(triplets([50, 40, 1], env=0), hardness=[5.0, 4.0, 0.0])
    assert stored_ids(ltm) == [40, 50]
    np.testing.assert_array_equal(sorted(ltm.hardness), [4.0, 5.0])


def test_units_are_created_per_anchor_environment():
    ltm = LongTermMemory(3, (1, 1), 1, np.random.default_rng(0))
    assert ltm.add(triplets([1, 2, 3, 4], env=[2, 0, 2, 2], neg_env=[0, 1, 1, 0]), [1.0, 1.0, 1.0, 2.0]) == (4, 0)
    units, sizes = ltm.unit_sizes()
    np.testing.assert_array_equal(units, [0, 2])  # negatives' environments get no unit
    np.testing.assert_array_equal(sizes, [1, 3])
    ltm.add(triplets([9], env=2), hardness=[0.5])  # unit 2 is full and 0.5 is the weakest
    assert stored_ids(ltm) == [1, 2, 3, 4]


def test_budget_keep_balances_units_and_redistributes_unused_slots():
    unit = np.array([0, 0, 0, 0, 1, 1, 1, 1, 2])
    h = np.array([5.0, 4, 3, 2, 9, 8, 1, 0, 7])
    # Quota 7 // 3 = 2: unit 0 keeps 5, 4; unit 1 keeps 9, 8; unit 2 its only 7. The 2 unused slots go to
    # the hardest of the rest: 3 and 2 (unit 0), not 1 and 0 (unit 1).
    np.testing.assert_array_equal(budget_keep(unit, h, 3, 7), [0, 1, 2, 3, 4, 5, 8])
    np.testing.assert_array_equal(budget_keep(unit, h, 3, 3), [0, 4, 8])  # one each, however hard unit 1 is
    np.testing.assert_array_equal(budget_keep(unit, h, 3, 2), [4, 5])  # quota 0: globally hardest
    np.testing.assert_array_equal(budget_keep(unit, h, 3, 100), np.arange(9))
    assert budget_keep(unit, h, 3, 0).size == 0
    with pytest.raises(ValueError, match="budget"):
        budget_keep(unit, h, 3, -1)


def test_consolidate_rescores_with_the_current_network_and_keeps_the_hardest_within_budget():
    ltm = LongTermMemory(4, (1, 1), 1, np.random.default_rng(0))
    for env, ids in ((0, [1, 2, 3, 4]), (1, [5, 6, 7, 8]), (2, [9])):
        ids = np.array(ids)
        stale = triplets(ids, env=env, first_id=10 * env)
        stale.desc[:] = -1.0
        ltm.add(stale, hardness=-ids.astype(float))  # stale descriptors, insertion scores in reverse order
    ltm.consolidate(pixel_embed, margin=0.1, budget=7)
    # Re-scored h = 0.1 + |a - p|^2 - |a - n|^2 = 0.1 + id^2 (anchor and negative pixels are 0).
    # Quota 2 per unit: {3, 4}, {7, 8}, {9}; the 2 free slots go to 6 and 5.
    assert len(ltm) == 7 and stored_ids(ltm) == [3, 4, 5, 6, 7, 8, 9]
    np.testing.assert_array_equal(ltm.unit_sizes()[1], [2, 4, 1])
    np.testing.assert_allclose(ltm.hardness, 0.1 + ltm.items.images[POSITIVE::3, 0, 0].astype(float) ** 2)
    np.testing.assert_array_equal(ltm.items.desc[:, 0], ltm.items.images[:, 0, 0])


def test_ltm_never_exceeds_unit_capacity_or_budget():
    rng = np.random.default_rng(3)
    ltm = LongTermMemory(5, (1, 1), 1, rng)
    for _ in range(30):
        n = int(rng.integers(1, 8))
        ids = rng.integers(1, 200, size=n)
        ltm.add(triplets(ids, env=rng.integers(0, 4, size=n)), hardness=rng.normal(size=n))
        assert ltm.unit_sizes()[1].max() <= 5
    for budget in (17, 9, 3):
        before_ids, before_unit = ltm.items.images[POSITIVE::3, 0, 0].copy(), ltm.unit_of
        ltm.consolidate(pixel_embed, margin=0.0, budget=budget)
        assert len(ltm) == min(budget, len(before_ids))
        # Within each unit the kept triplets are its hardest ones (h = id^2 here).
        for unit in np.unique(before_unit):
            kept = np.sort(ltm.items.images[POSITIVE::3, 0, 0][ltm.unit_of == unit])[::-1]
            hardest_first = np.sort(before_ids[before_unit == unit])[::-1]
            np.testing.assert_array_equal(kept, hardest_first[:len(kept)])


def test_items_flatten_triplets_with_anchor_positive_partners():
    ltm = LongTermMemory(4, (1, 1), 1, np.random.default_rng(0))
    ltm.add(triplets([7, 8], env=0), hardness=[1.0, 2.0])
    pool = ltm.items
    np.testing.assert_array_equal(pool.partner, [1, 0, -1, 4, 3, -1])
    np.testing.assert_array_equal(pool.images[POSITIVE::3, 0, 0], [7, 8])
    np.testing.assert_array_equal(pool.frame_id, np.arange(6))
    assert pool.positions.shape == (6, 3) and pool.desc.shape == (6, 1)
    assert pool.images[ANCHOR::3].tolist() == pool.images[NEGATIVE::3].tolist()


def test_state_dict_round_trip_reproduces_subsequent_behaviour():
    rng = np.random.default_rng(4)
    ltm = LongTermMemory(3, (1, 1), 1, rng)
    ltm.add(triplets([1, 2, 3, 4], env=[0, 0, 1, 1]), hardness=[1.0, 2.0, 3.0, 4.0])
    twin_rng = np.random.default_rng()
    twin_rng.bit_generator.state = rng.bit_generator.state
    twin = LongTermMemory(3, (1, 1), 1, twin_rng)
    twin.load_state_dict(ltm.state_dict())
    for mem in (ltm, twin):
        mem.add(triplets([5, 6, 7], env=[0, 0, 2]), hardness=[0.5, 9.0, 1.0])
        mem.consolidate(pixel_embed, margin=0.2, budget=4)
    for key in ('units', 'hardness'):
        np.testing.assert_array_equal(ltm.state_dict()[key], twin.state_dict()[key])
    for key, value in ltm.state_dict()['items'].items():
        np.testing.assert_array_equal(value, twin.state_dict()['items'][key])
    np.testing.assert_array_equal(ltm.sample(3), twin.sample(3))
    with pytest.raises(ValueError, match="unit_capacity"):
        LongTermMemory(2, (1, 1), 1, rng).load_state_dict(ltm.state_dict())


def test_sample_returns_distinct_triplets():
    ltm = LongTermMemory(10, (1, 1), 1, np.random.default_rng(0))
    assert ltm.sample(3).size == 0
    ltm.add(triplets(np.arange(1, 7), env=0), hardness=np.arange(6.0))
    idx = ltm.sample(4, np.random.default_rng(1))
    assert len(np.unique(idx)) == 4 and idx.max() < 6
    assert sorted(ltm.sample(50)) == list(range(6))


def test_bad_arguments_raise_clear_errors():
    ltm = LongTermMemory(2, (1, 1), 1, np.random.default_rng(0))
    two = triplets([1, 2], env=0)
    with pytest.raises(ValueError, match="images has shape"):
        ltm.add(two.take(np.arange(5)), hardness=[1.0, 2.0])
    floats = two.take(np.arange(6))
    floats.images = floats.images.astype(np.float32)
    with pytest.raises(ValueError, match="uint8"):
        ltm.add(floats, [1.0, 2.0])
    with pytest.raises(ValueError, match="finite"):
        ltm.add(two, hardness=[1.0, np.inf])
    with pytest.raises(ValueError, match="sorted distinct"):
        ltm.keep(np.array([1, 0]))
    with pytest.raises(ValueError, match="unit_capacity"):
        LongTermMemory(0, (1, 1), 1, np.random.default_rng(0))


def test_contains_and_keep_identify_triplets_by_frame_ids():
    ltm = LongTermMemory(4, (1, 1), 1, np.random.default_rng(0))
    ltm.add(triplets([7, 8, 9], env=0), hardness=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(ltm.contains(triplets([1, 2, 3], env=0)), [True, True, True])
    np.testing.assert_array_equal(ltm.contains(triplets([7, 8], env=0, first_id=6)), [True, False])
    ltm.keep(np.array([0, 2]))
    np.testing.assert_array_equal(ltm.items.frame_id, [0, 1, 2, 6, 7, 8])
    np.testing.assert_array_equal(ltm.hardness, [1.0, 3.0])


def test_forgetting_moves_hard_triplets_from_the_stm_into_the_ltm():
    """The call order OCLPlace uses: score, copy triplets out, then prune (which re-indexes the STM)."""
    from memory.hardness import forgetting_step
    from memory.short_term import ShortTermMemory

    # The six-item example of tests/test_hardness.py: pair 0 is easy, items 2 and 4 are hard.
    x = np.array([0.0, 2, 8, 11, 0, 3])
    env = np.array([0, 0, 0, 0, 1, 1])
    z = np.array([[0, 0], [1, 0], [0, 1], [3, 0], [0, 2], [2, 3]], dtype=np.float32)
    stm = ShortTermMemory(6, (1, 1), 2, np.random.default_rng(0))
    for p in range(3):
        stm.add_pair(pair(*(frame(i, x=x[i], env=env[i], image=np.full((1, 1), 10 * i), desc=z[i])
                            for i in (2 * p, 2 * p + 1))))
    items = stm.items
    out = forgetting_step(items.desc, items.positions, items.env, margin=0.5, tau_neg_m=10.0, pca_dim=2)
    hard = np.flatnonzero(out.item_hardness > 2.0)
    ltm = LongTermMemory(4, (1, 1), 2, np.random.default_rng(0))
    ltm.add(items.take(np.stack([hard, hard ^ 1, out.hardest[hard]], 1).ravel()), out.item_hardness[hard])
    stm.remove_pairs(out.prune_pairs)

    np.testing.assert_array_equal(ltm.items.images[:, 0, 0], [20, 30, 40, 40, 50, 20])
    np.testing.assert_array_equal(ltm.unit_sizes()[1], [1, 1])  # units of env 0 and env 1
    np.testing.assert_array_equal(stm.items.times, [2, 3, 4, 5])  # pair 0 forgotten, the rest moved down
