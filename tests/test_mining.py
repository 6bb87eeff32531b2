"""Loop-aware positives (Eq. 14-16) and hard-negative mining on hand-built item pools."""
import numpy as np
import pytest

from memory.mining import (BRANCH_LOOP, BRANCH_NEAREST, BRANCH_NONE, BRANCH_PARTNER, mine_negatives,
                           select_positives)
from memory.items import Items
from memory.rows import RowStack
from tests.items_helpers import make_items

# x position (m), time (s), env, partner. tau_pos = 5 m, gamma = 50 s.
POOL = np.array([
    # x,   t,  env, partner
    [0, 0, 0, 1],  # 0: C+ {1, 2, 3}; L {2, 3} -> loop, nearest in L is 2
    [1, 1, 0, 0],  # 1
    [2, 100, 0, 3],  # 2: revisit of the place of 0 and 1; L {0, 1} -> loop 1 (1 m) beats 0 (2 m)
    [3, 101, 0, 2],  # 3
    [100, 10, 0, 5],  # 4: C+ {5 (3 m), 6 (1 m)}, no loop -> its partner 5, although 6 is nearer
    [103, 11, 0, 4],  # 5
    [101, 12, 0, -1],  # 6: no partner -> nearest 4
    [300, 20, 0, 8],  # 7: partner 8 is 9 m away (outside C+) -> nearest 9
    [309, 21, 0, 7],  # 8
    [302, 22, 0, -1],  # 9
    [0, 500, 1, -1],  # 10: same numbers as item 0 but environment 1: alone there -> none
], dtype=np.float64)
ITEMS = make_items(POOL[:, 0], times=POOL[:, 1], env=POOL[:, 2], partner=POOL[:, 3])


def test_each_branch_of_loop_aware_selection():
    anchors = np.array([0, 2, 4, 6, 7, 10])
    pos, branch = select_positives(anchors, ITEMS, tau_pos_m=5.0, gamma_s=50.0)
    np.testing.assert_array_equal(pos, [2, 1, 5, 4, 9, -1])
    np.testing.assert_array_equal(branch, [BRANCH_LOOP, BRANCH_LOOP, BRANCH_PARTNER, BRANCH_NEAREST,
                                           BRANCH_NEAREST, BRANCH_NONE])


def test_other_environments_are_never_positives():
    # Item 10 sits at item 0's coordinates, 500 s later: ignoring env would make it 0's loop positive.
    pos, _ = select_positives(np.array([0, 10]), ITEMS, tau_pos_m=5.0, gamma_s=50.0)
    assert pos[0] == 2 and pos[1] == -1
    pos, branch = select_positives(np.array([0]), ITEMS, tau_pos_m=5.0,
                                   gamma_s=400.0)
    assert pos[0] == 1 and branch[0] == BRANCH_PARTNER  # no same-env item is 400 s away


def test_plain_pair_replay_without_loop_awareness():
    pos, branch = select_positives(np.array([0, 6, 7]), ITEMS, tau_pos_m=5.0,
                                   gamma_s=50.0, loop_aware=False)
    np.testing.assert_array_equal(pos, [1, -1, 8])
    np.testing.assert_array_equal(branch, [BRANCH_PARTNER, BRANCH_NONE, BRANCH_PARTNER])


# Negatives: anchor 0 at x = 0 with positive 1; tau_neg = 10 m.
NEG_X = np.array([0.0, 1.0, 5.0, 20.0, 0.0, 50.0])
NEG_ENV = np.array([0, 0, 0, 0, 1, 0])
NEG_DESC = np.array([[0.0, 0], [0.1, 0], [0.2, 0], [1.0, 0], [0.5, 0], [3.0, 0]], dtype=np.float32)
NEG = make_items(NEG_X, desc=NEG_DESC, env=NEG_ENV)


def test_negatives_exclude_anchor_positive_and_near_items_and_are_sorted():
    # Anchor 0: 1 is its positive, 2 lies 5 m away; valid are 3 (D_f 1), 4 (other env, 0.25), 5 (9).
    # Anchor 3 (x = 20, no positive): nothing within 10 m but itself; order 4, 2, 1, 0, 5.
    neg, valid = mine_negatives(np.array([0, 3]), np.array([1, -1]), NEG,
                                tau_neg_m=10.0, k=5)
    np.testing.assert_array_equal(neg, [[4, 3, 5, -1, -1], [4, 2, 1, 0, 5]])
    np.testing.assert_array_equal(valid, [[True, True, True, False, False], [True] * 5])


def test_negatives_take_the_k_closest_and_pad_beyond_the_pool():
    neg, valid = mine_negatives(np.array([0]), np.array([1]), NEG, tau_neg_m=10.0, k=2)
    np.testing.assert_array_equal(neg, [[4, 3]])
    assert valid.all()
    neg, valid = mine_negatives(np.array([0]), np.array([1]), NEG, tau_neg_m=10.0, k=9)
    np.testing.assert_array_equal(neg, [[4, 3, 5] + [-1] * 6])
    assert valid.sum() == 3 and not valid[0, 3:].any()


def test_no_valid_negatives_gives_an_all_padding_row():
    neg, valid = mine_negatives(np.array([0]), np.array([1]), NEG.take(np.arange(3)),
                                tau_neg_m=10.0, k=3)
    assert (neg == -1).all() and not valid.any()


def test_empty_batches_and_bad_arguments():
    pos, branch = select_positives(np.zeros(0, int), ITEMS, 5.0, 50.0)
    assert pos.shape == branch.shape == (0,)
    neg, valid = mine_negatives(np.zeros(0, int), np.zeros(0, int), NEG, 10.0, 3)
    assert neg.shape == valid.shape == (0, 3)
    with pytest.raises(ValueError, match="k must be"):
        mine_negatives(np.array([0]), np.array([1]), NEG, 10.0, 0)
    with pytest.raises(ValueError, match="anchor_idx"):
        select_positives(np.array([11]), ITEMS, 5.0, 50.0)


def test_the_positive_is_excluded_even_beyond_tau_neg():
    # tau_neg = 0.5 m: item 1 (1 m away, the closest descriptor) is only excluded because it is the positive.
    neg, valid = mine_negatives(np.array([0]), np.array([1]), NEG, tau_neg_m=0.5, k=3)
    np.testing.assert_array_equal(neg, [[2, 4, 3]])
    assert valid.all()


def test_negatives_over_a_row_stack_equal_those_over_the_copied_array():
    # A replay pool's descriptors are the STM's and LTM's arrays side by side (memory.rows.RowStack, no copy);
    # mining block by block must rank exactly as over their concatenation. Integer-valued descriptors make
    # every distance exact, so this checks the indexing; real float32 descriptors can differ in the last bit
    # (OpenBLAS picks its kernel by shape).
    desc = np.random.default_rng(3).integers(-4, 5, size=(len(POOL), 6)).astype(np.float32)
    stacked = RowStack([desc[:4], RowStack([desc[4:5], desc[5:]])])
    anchors, pos = np.array([0, 4, 7, 10]), np.array([1, 5, 9, -1])
    plain = make_items(POOL[:, 0], desc=desc, times=POOL[:, 1], env=POOL[:, 2], partner=POOL[:, 3])
    expected = mine_negatives(anchors, pos, plain, tau_neg_m=5.0, k=4)
    plain.desc = stacked
    got = mine_negatives(anchors, pos, plain, tau_neg_m=5.0, k=4)
    for e, g in zip(expected, got):
        np.testing.assert_array_equal(g, e)


def test_row_stack_gathers_rows_in_order_and_rejects_bad_indices():
    a, b = np.arange(6).reshape(3, 2), 10 + np.arange(4).reshape(2, 2)
    rows = RowStack([a, b])
    assert len(rows) == 5 and rows.shape == (5, 2) and [len(p) for p in rows.parts] == [3, 2]
    np.testing.assert_array_equal(rows[np.array([4, 0, 3, 3, 2])], np.concatenate([a, b])[[4, 0, 3, 3, 2]])
    assert rows[np.array([], dtype=np.int64)].shape == (0, 2)
    with pytest.raises(IndexError, match=r"\[0, 5\)"):
        rows[np.array([5])]
    with pytest.raises(IndexError, match="1-D integer"):
        rows[np.array([0.0])]
    with pytest.raises(ValueError, match="part 1"):
        RowStack([a, b.astype(np.float32)])


# Copies of one frame (equal frame_id): x, frame id, descriptor. Anchor 0 (x = 0) has positive 1 (x = 2).
COPIES = make_items([0.0, 2, 50, 50, 60, 70, 2, 0], frame_id=[0, 1, 2, 2, 3, 4, 1, 0],
                    desc=[[0.0], [0.1], [0.5], [0.4], [0.6], [0.9], [0.1], [0.0]])


def test_negatives_are_distinct_frames_each_at_its_closest_copy():
    # Frame 2 is stored twice (rows 2 and 3, D_f 0.25 and 0.16): it counts once, at row 3, and the next
    # negatives are frames 3 and 4. Without de-duplication the two copies would fill two of the K slots.
    neg, valid = mine_negatives(np.array([0]), np.array([1]), COPIES, tau_neg_m=10.0, k=3)
    np.testing.assert_array_equal(neg, [[3, 4, 5]])
    assert valid.all()
    neg, valid = mine_negatives(np.array([0]), np.array([1]), COPIES, tau_neg_m=10.0, k=4)
    np.testing.assert_array_equal(neg, [[3, 4, 5, -1]])  # 3 distinct valid frames exist, not 4
    np.testing.assert_array_equal(valid, [[True, True, True, False]])


def test_copies_of_the_anchor_and_positive_are_never_negatives_or_positives():
    # tau_neg = 0: only frame ids keep row 7 (a copy of the anchor) and row 6 (of the positive) out.
    neg, valid = mine_negatives(np.array([0]), np.array([1]), COPIES, tau_neg_m=0.0, k=8)
    assert set(neg[valid].tolist()) == {3, 4, 5}
    # The anchor's own copy (row 7, 0 m away) is not its nearest positive: frame 1 (2 m) is.
    no_partner = make_items([0.0, 2, 0], frame_id=[0, 1, 0])
    pos, branch = select_positives(np.array([0]), no_partner, tau_pos_m=5.0, gamma_s=50.0)
    assert pos[0] == 1 and branch[0] == BRANCH_NEAREST


def test_distinct_negatives_over_a_row_stack_of_stm_and_ltm_copies():
    # The OCLPlace pool: the LTM holds copies of STM frames. Mined over the stack, the K negatives of every
    # anchor are K distinct frames, as many as a copy-free pool gives.
    rng = np.random.default_rng(0)
    n, dim = 40, 8
    stm = make_items(10.0 * np.arange(n), desc=rng.standard_normal((n, dim)), frame_id=np.arange(n))
    ltm = stm.take(rng.integers(0, n, 60))  # 60 copies, many frames twice or more
    pool = Items.concat([stm, ltm])
    anchors = np.arange(0, n, 3)
    neg, valid = mine_negatives(anchors, np.full(len(anchors), -1), pool, tau_neg_m=5.0, k=5)
    assert valid.all()
    for row in pool.frame_id[neg]:
        assert len(set(row.tolist())) == 5
    expected, _ = mine_negatives(anchors, np.full(len(anchors), -1), stm, tau_neg_m=5.0, k=5)
    np.testing.assert_array_equal(pool.frame_id[neg], stm.frame_id[expected])


def test_a_frame_is_no_negative_when_any_of_its_copies_is_near():
    # SLAM (loop_closure.py): a loop match's copy placed at the query's drifted odometry position, 30.5 m from
    # its first visit (row 4, frame 1). Anchor 3 (x = 6) excludes frame 1 by its row 1 (4 m away), so the far
    # copy, the closest descriptor, must not make frame 1 its hardest negative; frame 4 (x = 40) still is one.
    placed = make_items([0.0, 2, 4, 6, 30.5, 40], frame_id=[0, 1, 2, 3, 1, 4],
                        desc=[[0.5], [0.4], [0.2], [0.0], [0.1], [0.3]])
    neg, valid = mine_negatives(np.array([3]), np.array([2]), placed, tau_neg_m=7.0, k=2)
    np.testing.assert_array_equal(neg, [[5, -1]])
    np.testing.assert_array_equal(valid, [[True, False]])
