"""Short-term memory: reservoir rule over pairs, forgetting compaction, refresh, state round trip, pairing."""
import numpy as np
import pytest
import scipy.stats
import torch

import memory.short_term as short_term
from memory.reservoir import reservoir_slot
from memory.short_term import PairFormer, RecentPairs, ShortTermMemory
from tests.items_helpers import frame, pair

N_STREAM, K_PAIRS, N_SEEDS = 40, 10, 2000


def inclusion_counts() -> np.ndarray:
    """How often each of the N_STREAM offered pairs ends up in a k-pair STM, over N_SEEDS seeds."""
    counts = np.zeros(N_STREAM, dtype=np.int64)
    for seed in range(N_SEEDS):
        stm = ShortTermMemory(2 * K_PAIRS, (1, 1), 1, np.random.default_rng(seed))
        for p in range(N_STREAM):
            stm.add_pair(pair(frame(p), frame(p)))
        counts[stm.items.times[0::2].astype(int)] += 1
    return counts


def test_reservoir_inclusion_is_uniform_k_over_n():
    counts = inclusion_counts()
    assert counts.sum() == N_SEEDS * K_PAIRS
    stat, p = scipy.stats.chisquare(counts, np.full(N_STREAM, N_SEEDS * K_PAIRS / N_STREAM))
    assert p > 1e-3, (stat, counts)


def test_same_test_rejects_a_biased_reservoir(monkeypatch):
    # A plausible bug: the draw uses the number of offers since the memory filled up, not all offers,
    # so late pairs almost always get in (recency bias).
    def counter_reset_rule(n_offered, capacity, rng):
        j = int(rng.integers(n_offered - capacity))
        return j if j < capacity else None

    monkeypatch.setattr(short_term, "reservoir_slot", counter_reset_rule)
    counts = inclusion_counts()
    stat, p = scipy.stats.chisquare(counts, np.full(N_STREAM, N_SEEDS * K_PAIRS / N_STREAM))
    assert p < 1e-3 and stat > 10 * scipy.stats.chi2.ppf(0.999, N_STREAM - 1), stat


def test_reservoir_slot_fill_phase_and_bad_arguments():
    rng = np.random.default_rng(0)
    state = rng.bit_generator.state
    assert [reservoir_slot(n, 3, rng) for n in (1, 2, 3)] == [0, 1, 2]
    assert rng.bit_generator.state == state  # no draw while filling
    with pytest.raises(ValueError, match="capacity"):
        reservoir_slot(1, 0, rng)
    with pytest.raises(ValueError, match="n_offered"):
        reservoir_slot(0, 3, rng)


def test_free_slots_after_forgetting_are_filled_without_a_draw_and_the_counter_keeps_counting():
    rng = np.random.default_rng(1)
    stm = ShortTermMemory(10, (1, 1), 1, rng)
    for p in range(8):
        stm.add_pair(pair(frame(p), frame(p)))
    assert stm.n_pairs == 5 and stm.n_offered == 8
    stm.remove_pairs(np.array([1, 3]))
    state = rng.bit_generator.state
    assert stm.add_pair(pair(frame(100), frame(100))) == 3
    assert stm.add_pair(pair(frame(101), frame(101))) == 4
    assert rng.bit_generator.state == state
    assert stm.n_offered == 10 and stm.n_pairs == 5
    # Full again: the 11th offer draws j ~ U{0..10} from the same generator, replacing pair j if j < 5.
    twin = np.random.default_rng()
    twin.bit_generator.state = rng.bit_generator.state
    assert stm.add_pair(pair(frame(102), frame(102))) == reservoir_slot(11, 5, twin)


def test_remove_pairs_keeps_pairs_adjacent_and_in_order():
    stm = ShortTermMemory(12, (1, 1), 1, np.random.default_rng(0))
    for p in range(6):
        stm.add_pair(pair(frame(p, x=p), frame(p, x=p + 0.5, time=p + 0.25)))
    stm.remove_pairs(np.array([4, 0, 4, 2]))
    assert len(stm) == 6 and stm.n_pairs == 3
    np.testing.assert_array_equal(stm.items.times, [1, 1.25, 3, 3.25, 5, 5.25])
    np.testing.assert_array_equal(stm.items.positions[:, 0], [1, 1.5, 3, 3.5, 5, 5.5])
    np.testing.assert_array_equal(stm.items.desc[:, 0], [1, 1, 3, 3, 5, 5])
    np.testing.assert_array_equal(stm.items.partner, [1, 0, 3, 2, 5, 4])
    with pytest.raises(ValueError, match="remove_pairs"):
        stm.remove_pairs(np.array([3]))


def test_views_are_read_only_and_taken_items_are_copies():
    stm = ShortTermMemory(4, (1, 1), 1, np.random.default_rng(0))
    stm.add_pair(pair(frame(7, env=3), frame(8, env=3)))
    with pytest.raises(ValueError):
        stm.items.desc[0] = 0.0
    with pytest.raises(ValueError):
        stm.items.frame_id[0] = 1
    taken = stm.items.take(np.array([1, 0]))
    np.testing.assert_array_equal(taken.env, [3, 3])
    np.testing.assert_array_equal(taken.desc[:, 0], [8, 7])
    np.testing.assert_array_equal(taken.frame_id, [8, 7])
    np.testing.assert_array_equal(taken.partner, [1, 0])  # partners follow the rows they were taken to
    taken.desc[:] = -1
    assert stm.items.desc[0, 0] == 7
    np.testing.assert_array_equal(stm.items.take(np.array([1])).partner, [-1])  # partner not taken


class TinyNet(torch.nn.Module):
    """uint8 (n, H, W) -> float32 (n, 4): one conv, then a global average pool."""

    def __init__(self):
        super().__init__()
        self.conv = torch.nn.Conv2d(1, 4, 3, padding=1)

    def forward(self, x):
        return self.conv(x).mean(dim=(2, 3))

    def embed(self, images: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self(torch.tensor(images).float()[:, None] / 255.0).numpy()  # copies: views are read-only


def test_refresh_recomputes_descriptors_after_a_weight_update():
    torch.manual_seed(0)
    net = TinyNet()
    rng = np.random.default_rng(0)
    stm = ShortTermMemory(10, (6, 6), 4, rng)
    for p in range(5):
        images = rng.integers(0, 256, size=(2, 6, 6), dtype=np.uint8)
        desc = net.embed(images)
        stm.add_pair(pair(frame(2 * p, image=images[0], desc=desc[0]),
                          frame(2 * p + 1, image=images[1], desc=desc[1])))
    before = stm.items.desc.copy()
    stm.refresh(net.embed, chunk_size=3)
    np.testing.assert_allclose(stm.items.desc, before, rtol=1e-5, atol=1e-6)  # same weights, same descriptors

    opt = torch.optim.SGD(net.parameters(), lr=0.5)
    loss = net(torch.tensor(stm.items.images).float()[:, None] / 255.0).pow(2).sum()
    opt.zero_grad()
    loss.backward()
    opt.step()
    stm.refresh(net.embed, chunk_size=3)
    assert np.abs(stm.items.desc - before).max() > 1e-3
    np.testing.assert_allclose(stm.items.desc, net.embed(stm.items.images), rtol=1e-5, atol=1e-6)


def test_refresh_rejects_a_wrong_descriptor_shape():
    stm = ShortTermMemory(4, (1, 1), 3, np.random.default_rng(0))
    stm.add_pair(pair(frame(1, dim=3), frame(2, dim=3)))
    with pytest.raises(ValueError, match="embed_fn"):
        stm.refresh(lambda images: np.zeros((len(images), 2), np.float32))


def test_state_dict_round_trip_reproduces_subsequent_behaviour():
    rng = np.random.default_rng(5)
    stm = ShortTermMemory(8, (1, 1), 1, rng)
    for p in range(20):
        stm.add_pair(pair(frame(p), frame(p)))
    stm.remove_pairs(np.array([0]))
    state = stm.state_dict()

    twin_rng = np.random.default_rng()
    twin_rng.bit_generator.state = rng.bit_generator.state
    twin = ShortTermMemory(8, (1, 1), 1, twin_rng)
    twin.load_state_dict(state)
    slots = [stm.add_pair(pair(frame(p), frame(p))) for p in range(20, 60)]
    twin_slots = [twin.add_pair(pair(frame(p), frame(p))) for p in range(20, 60)]
    assert slots == twin_slots and stm.n_offered == twin.n_offered == 60
    assert any(s is None for s in slots) and any(s is not None for s in slots)
    np.testing.assert_array_equal(stm.items.times, twin.items.times)
    np.testing.assert_array_equal(stm.sample(5), twin.sample(5))
    with pytest.raises(ValueError, match="capacity_items"):
        ShortTermMemory(10, (1, 1), 1, rng).load_state_dict(state)


def test_sample_returns_distinct_live_items():
    stm = ShortTermMemory(20, (1, 1), 1, np.random.default_rng(0))
    assert stm.sample(4).shape == (0,)
    for p in range(3):
        stm.add_pair(pair(frame(p), frame(p)))
    idx = stm.sample(4, np.random.default_rng(1))
    assert len(np.unique(idx)) == 4 and idx.min() >= 0 and idx.max() < 6
    assert sorted(stm.sample(100)) == list(range(6))


def test_bad_arguments_raise_clear_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="capacity_items"):
        ShortTermMemory(7, (1, 1), 1, rng)
    stm = ShortTermMemory(4, (2, 2), 1, rng)
    two = pair(frame(0, image=np.zeros((2, 2))), frame(1, image=np.zeros((2, 2))))
    two.images = two.images.astype(np.float32)
    with pytest.raises(ValueError, match="uint8"):
        stm.add_pair(two)
    with pytest.raises(ValueError, match="images has shape"):
        stm.add_pair(pair(frame(0), frame(1)))  # 1x1 images in a 2x2 memory
    with pytest.raises(ValueError, match="tau_min_m"):
        PairFormer(tau_min_m=6.0, tau_pos_m=5.0)


def test_pair_former_spatial_constraint_prefers_the_latest_candidate():
    former = PairFormer(tau_min_m=0.5, tau_pos_m=5.0)
    assert former.push(frame(0, x=0.0)) is None  # nothing earlier
    assert former.push(frame(1, x=0.3)) is None  # 0.3 m away: too close
    assert former.push(frame(2, x=1.0)).times[1] == 1  # 1.0 m and 0.7 m both qualify: the latest wins
    assert former.push(frame(3, x=20.0)) is None  # every earlier frame is too far
    assert former.push(frame(4, x=25.0)).times[1] == 3  # exactly tau_pos away still pairs
    assert former.push(frame(5, x=25.4)) is None  # 0.4 m to frame 4 (too close), 5.4 m to frame 3 (too far)


def test_pair_former_never_pairs_across_environments_and_is_causal():
    former = PairFormer(tau_min_m=0.5, tau_pos_m=5.0)
    former.push(frame(0, x=0.0, env=0))
    assert former.push(frame(1, x=1.0, env=1)) is None  # 1 m in numbers, but another coordinate frame
    assert former.push(frame(2, x=2.0, env=1)).times[1] == 1
    with pytest.raises(ValueError, match="causal"):
        former.push(frame(0, x=3.0, env=1, time=1.5))


def test_pair_former_window_bounds_the_candidates():
    former = PairFormer(tau_min_m=0.5, tau_pos_m=5.0, window_frames=2)
    former.push(frame(0, x=0.0))
    former.push(frame(1, x=10.0))
    former.push(frame(2, x=10.1))  # evicts frame 0
    assert former.push(frame(3, x=3.0)) is None  # frame 0 (3 m) would qualify, but it left the window


def test_recent_pairs_keep_the_newest_pairs_with_newer_frames_at_even_rows():
    recent = RecentPairs(2)
    assert recent.items() is None
    for p in range(3):
        recent.append(pair(frame(10 * p + 1), frame(10 * p)))
    items = recent.items()
    np.testing.assert_array_equal(items.frame_id, [11, 10, 21, 20])  # the oldest pair left the window
    np.testing.assert_array_equal(items.partner, [1, 0, 3, 2])
    twin = RecentPairs(2)
    twin.load_state_dict(recent.state_dict())
    np.testing.assert_array_equal(twin.items().frame_id, items.frame_id)
