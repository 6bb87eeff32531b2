"""Methods (methods/*.py): every registered method on a tiny synthetic stream, then one test per mechanism of
the baselines (paper Sec. V-C): EWC++ penalty and online Fisher, A-GEM projection, LwF / InCloud distillation,
ER / finetune batch composition, InCloud's environment-balanced memory.

The world: random 32x32 uint8 images on a circular trajectory of radius 4 m, frames 1 m apart (a loop every
25 frames), one environment per call; a BEVPlace(rotations=2, width=8, num_clusters=4) -> 64-D descriptors.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from datasets.stream import Frame
from methods import METHODS, get_method
from methods.agem import project_gradient
from memory.batches import TripletBatch
from memory.items import Items
from methods.ewcpp import OnlineFisher, ewc_penalty
from methods.incloud import BalancedPairMemory, angle_potentials, angular_distillation
from methods.lwf import kl_distillation
from models.bevplace import BEVPlace, network_input
from models.losses import lazy_triplet_loss
from utils.config import ConfigError, load_config
from utils.io import atomic_torch_save, torch_load
from tests.items_helpers import make_items

S = 32  # image side, px
SMALL = ['memory.size=24', 'memory.negatives=2', 'memory.tau_neg_m=3.0', 'memory.refresh_every=8',
         'ocl.batch_size=4', 'ocl.eval_batch=16', 'methods.ewcpp.update_every=2',
         'methods.oclplace.forget_every=6', 'methods.oclplace.pca_dim=8']
PAPER_ORDER = ['source_only', 'finetune', 'lwf', 'ewcpp', 'agem', 'er', 'incloud', 'oclplace']


@pytest.fixture(autouse=True, scope='module')
def one_thread():
    """Tiny convolutions: one thread is faster than two, and far faster on a CPU shared with other jobs."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def loop_frames(env: int, n: int, seed: int, start: int = 0) -> list[Frame]:
    """Frames start..start+n-1 of environment `env`: 1 m apart on a circle of radius 4 m, 1 s apart."""
    rng = np.random.default_rng([seed, env])
    images = rng.integers(0, 256, (start + n, S, S), dtype=np.uint8)[start:]
    angle = np.arange(start, start + n) / 4.0  # rad; arc length 1 m per frame
    pos = np.stack([4 * np.cos(angle), 4 * np.sin(angle), np.zeros(n)], axis=1)
    return [Frame(index=start + i, image=images[i], position=pos[i], time=float(start + i), env=env)
            for i in range(n)]


def make_method(name: str, *overrides: str, seed: int = 0):
    cfg = load_config(None, [f'method.name={name}', *SMALL, *overrides])
    model = BEVPlace(rotations=2, width=8, num_clusters=4, generator=torch.Generator().manual_seed(seed))
    return get_method(name)(model, cfg, (S, S), torch.device('cpu'), np.random.default_rng(seed))


def stream(method, env: int, n: int, start: int = 0, seed: int = 0) -> list[dict]:
    return [method.observe([f]) for f in loop_frames(env, n, seed, start)]


def after_first_env(name: str, *overrides: str, n2: int = 6):
    """A method that streamed 10 frames of environment 1, crossed the boundary and streamed n2 of env 2."""
    m = make_method(name, *overrides)
    m.begin_env(1)
    stream(m, 1, 10)
    m.end_env(1)
    m.begin_env(2)
    stream(m, 2, n2)
    return m


def flat_params(model: torch.nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def reg(m, batch: TripletBatch, term: str) -> float:
    """The method's regulariser `term` on `batch` at its current parameters and mode."""
    return float(m.regularizers(batch, m.forward(batch.images))[term].detach())


def current_gradient(m, batch: TripletBatch) -> torch.Tensor:
    """Flat gradient of the plain triplet loss on `batch` at the method's current parameters (train mode)."""
    m.model.train()
    z = m.forward(batch.images)
    loss = lazy_triplet_loss(z[batch.anchor], z[batch.positive], z[batch.negatives], margin=m.mem['margin'],
                             neg_mask=torch.from_numpy(batch.valid))
    m.opt.zero_grad()
    loss.backward()
    g = torch.cat([p.grad.reshape(-1).clone() for p in m.model.parameters()])
    m.opt.zero_grad()
    return g


# ---- registry ----

def test_registry_is_the_papers_order_and_names_match_modules():
    assert list(METHODS) == PAPER_ORDER + ["joint"]  # then the upper bound (not in the paper)
    for name, cls in METHODS.items():
        assert cls.name == name and cls.__module__ == f'methods.{name}'
        assert name in load_config(None)['methods']


def test_unknown_method_lists_the_valid_ones():
    with pytest.raises(ConfigError, match='unknown method .*finetune.*incloud'):
        get_method('finetuning')


@pytest.mark.parametrize('name', list(METHODS))
def test_three_online_steps_with_finite_losses(name):
    m = after_first_env(name, n2=4)
    before = flat_params(m.model)
    logs = stream(m, 2, 3, start=4)
    if m.trains:
        assert all('triplet' in log for log in logs), logs
        assert all(math.isfinite(v) for log in logs for v in log.values()), logs
        assert not torch.equal(before, flat_params(m.model))
    else:
        assert logs == [{}, {}, {}] and torch.equal(before, flat_params(m.model))
    images = np.stack([f.image for f in loop_frames(3, 5, seed=1)])
    desc = m.embed(images)
    assert desc.shape == (5, m.dim) and np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)


@pytest.mark.parametrize('name', [n for n, cls in METHODS.items() if cls.trains])
def test_a_restored_checkpoint_makes_the_same_next_step(name, tmp_path):
    a = after_first_env(name, n2=4)
    atomic_torch_save(tmp_path / 'ckpt.pth', a.state_dict())
    b = make_method(name, seed=7)
    b.load_state_dict(torch_load(tmp_path / 'ckpt.pth'))
    b.rng.bit_generator.state = a.rng.bit_generator.state  # run_ocl.py restores the run's rng likewise
    log_a, log_b = stream(a, 2, 2, start=4), stream(b, 2, 2, start=4)
    assert log_a[-1] and [sorted(log) for log in log_a] == [sorted(log) for log in log_b]
    assert all(la[k] == pytest.approx(lb[k], rel=1e-5) for la, lb in zip(log_a, log_b) for k in la)
    assert torch.allclose(flat_params(a.model), flat_params(b.model), atol=1e-6)


# ---- joint: trains once, on every environment ----

def test_joint_fit_visits_every_pair_of_every_environment_each_epoch(monkeypatch):
    from datasets.cache import BevSequence
    m = make_method('joint', 'methods.joint.epochs=2')
    seqs = []
    for env in range(3):
        f = loop_frames(env, 9, seed=env)
        seqs.append(BevSequence(f'e{env}', np.stack([x.image for x in f]), np.stack([x.position for x in f]),
                                np.array([x.time for x in f])))
    pairs = np.concatenate([m._pairs(Items.of_sequence(q, k, np.zeros((9, m.dim)), 9 * k))
                            for k, q in enumerate(seqs)])
    # the stream's pairs: each frame with the one before it (1 m apart), never across environments
    assert pairs.tolist() == [[i, i - 1] for e in range(3) for i in range(9 * e + 1, 9 * e + 9)]
    anchors, seen_envs = [], set()

    def step(batch):
        a = batch.items.frame_id[batch.anchor]
        anchors.extend(a.tolist())
        seen_envs.update(batch.items.env[batch.anchor].tolist())
        assert (np.abs(batch.items.frame_id[batch.positive] - a) == 1).all()  # the pair's other frame
        return {}

    before = flat_params(m.model)
    m.fit(seqs)
    assert not torch.equal(before, flat_params(m.model)) and m.steps == 2 * 12  # 2 epochs of 48 anchors / 4
    monkeypatch.setattr(m, 'train_step', step)
    m.fit(seqs)
    ends = [9 * e + k for e in range(3) for k in (0, 8)]  # in one pair only
    counts = np.bincount(anchors, minlength=27)
    assert seen_envs == {0, 1, 2} and all(counts[i] == (2 if i in ends else 4) for i in range(27))
    assert not m.observe(loop_frames(1, 2, seed=0))  # nothing is learned from the stream


def test_joint_fit_resumed_from_a_mid_fit_checkpoint_ends_where_an_uninterrupted_fit_ends(tmp_path):
    from datasets.cache import BevSequence
    from utils.seed import rng_state, set_rng_state
    over = ('methods.joint.epochs=2', 'ocl.ckpt_every=5', 'memory.refresh_every=7')
    seqs = []
    for env in range(3):
        f = loop_frames(env, 9, seed=env)
        seqs.append(BevSequence(f'e{env}', np.stack([x.image for x in f]), np.stack([x.position for x in f]),
                                np.array([x.time for x in f])))
    m, saved = make_method('joint', *over), []

    def save():  # as run_ocl.py saves last.pth: the method's state and the run's rng, through a file
        saved.append(tmp_path / f'{len(saved)}.pth')
        atomic_torch_save(saved[-1], {'method': m.state_dict(), 'rng': rng_state(m.rng)})

    m.fit(seqs, save=save)
    assert len(saved) == 4 and m.fit_state is None and m.extra_state() == {'fit': None}  # at steps 5 10 15 20 of 24
    killed = torch_load(saved[2])  # step 15: in the second epoch, after two refreshes
    assert int(killed['method']['extra']['fit']['t']) == 15
    r = make_method('joint', *over, seed=1)  # another start: everything must come from the checkpoint
    r.load_state_dict(killed['method'])
    set_rng_state(r.rng, killed['rng'])
    r.fit(seqs)
    assert r.steps == m.steps == 24 and torch.equal(flat_params(r.model), flat_params(m.model))


# ---- finetune and ER: what a batch is made of ----

def test_finetune_trains_on_the_current_environment_only():
    m = make_method('finetune')
    m.begin_env(1)
    stream(m, 1, 10)
    m.end_env(1)
    m.begin_env(2)
    assert len(m.stm) == 0 and m.stm.n_offered == 0
    stream(m, 2, 6)
    assert set(m.stm.items.env.tolist()) == {2}
    batch = m.make_batch()
    assert len(batch.anchor) == m.ocl['batch_size'] and set(batch.source) == {'stm'}
    env2 = {f.image.tobytes() for f in loop_frames(2, 6, seed=0)}
    assert {batch.images[i].tobytes() for i in batch.anchor} <= env2


@pytest.mark.parametrize('ratio, n_replay', [(0.25, 1), (0.5, 2), (1.0, 4)])
def test_er_batch_follows_the_replay_ratio(ratio, n_replay):
    m = after_first_env('er', f'methods.er.replay_ratio={ratio}')
    assert set(m.stm.items.env.tolist()) == {1, 2}  # the reservoir spans the stream: never cleared
    batch = m.make_batch()
    b = m.ocl['batch_size']
    assert (batch.source == 'stm').sum() == n_replay and (batch.source == 'current').sum() == b - n_replay
    newest = [im.tobytes() for im in m.recent.items().images[0::2][len(m.recent) - (b - n_replay):]]
    assert [batch.images[i].tobytes() for i in batch.anchor[batch.source == 'current']] == newest


def test_er_keeps_the_replay_count_when_few_current_pairs_exist():
    m = after_first_env('er', n2=2)  # one pair of env 2 so far
    batch = m.make_batch()
    assert (batch.source == 'current').sum() == 1 and (batch.source == 'stm').sum() == 2


# ---- EWC++ ----

def test_ewc_penalty_is_zero_at_the_anchor_and_grows_quadratically():
    g = torch.Generator().manual_seed(0)
    params = [torch.randn(3, 2, generator=g), torch.randn(4, generator=g)]
    fisher = [torch.rand(3, 2, generator=g), torch.rand(4, generator=g)]
    anchor = [p.clone() for p in params]
    direction = [torch.randn(p.shape, generator=g) for p in params]
    assert float(ewc_penalty(params, fisher, anchor, 10.0)) == 0.0
    unit = sum(float((f * d ** 2).sum()) for f, d in zip(fisher, direction))
    values = [float(ewc_penalty([p + s * d for p, d in zip(params, direction)], fisher, anchor, 10.0))
              for s in (0.1, 0.2, 0.4)]
    assert values == pytest.approx([10.0 * s ** 2 * unit for s in (0.1, 0.2, 0.4)], rel=1e-5)
    assert values[0] < values[1] < values[2]


def test_online_fisher_follows_the_ema_on_a_toy_model():
    """Loss (w.x - y)^2 on a linear model: g = 2 (w.x - y) x in closed form, F by hand every 2 steps."""
    rng = np.random.default_rng(0)
    lin = torch.nn.Linear(3, 1, bias=False)
    with torch.no_grad():
        lin.weight.copy_(torch.tensor([[0.5, -1.0, 2.0]]))
    fisher = OnlineFisher(list(lin.parameters()), alpha=0.9, update_every=2)
    expected, acc = np.zeros(3), np.zeros(3)
    for t in range(6):
        x, y = rng.normal(size=3), rng.normal()
        lin.zero_grad()
        ((lin(torch.tensor(x, dtype=torch.float32)) - y) ** 2).sum().backward()
        fisher.accumulate([lin.weight.grad])
        w = lin.weight.detach().numpy().ravel().astype(np.float64)
        acc += (2 * (w @ x - y) * x) ** 2
        if t % 2 == 1:
            expected, acc = 0.9 * acc / 2 + 0.1 * expected, np.zeros(3)
        with torch.no_grad():
            lin.weight.sub_(0.1 * lin.weight.grad)  # the parameters move, as in training
    assert np.allclose(fisher.fisher[0].numpy().ravel(), expected, rtol=1e-5)
    assert fisher.n_acc == 0
    norm = fisher.normalised()[0].numpy().ravel()
    assert norm.max() == pytest.approx(1.0) and np.allclose(norm, expected / expected.max(), rtol=1e-5)


def test_online_fisher_window_is_reset_at_a_boundary():
    # 15 steps of g = 1, a boundary, then g = 3 (alpha 0.9, an EMA update every 10 steps). The official code
    # resets the partial window at each task end: after 10 more steps F = 0.1 * 0.9 + 0.9 * 9 = 8.19 (mixing
    # the 5 old steps into the window would give 0.1 * 0.9 + 0.9 * 5 = 4.59 after 5 steps).
    p = torch.zeros(1)
    fisher = OnlineFisher([p], alpha=0.9, update_every=10)
    for _ in range(15):
        fisher.accumulate([torch.ones(1)])
    assert float(fisher.fisher[0]) == pytest.approx(0.9) and fisher.n_acc == 5
    fisher.reset_window()
    for step in range(10):
        fisher.accumulate([torch.full((1,), 3.0)])
        if step == 4:
            assert float(fisher.fisher[0]) == pytest.approx(0.9)  # no update with half a window
    assert float(fisher.fisher[0]) == pytest.approx(8.19)
    m = make_method('ewcpp', 'methods.ewcpp.update_every=4')
    m.begin_env(1)
    stream(m, 1, 10)
    assert m.fisher.n_acc > 0  # a partial window is open ...
    m.end_env(1)
    assert m.fisher.n_acc == 0 and all(float(a.abs().sum()) == 0 for a in m.fisher.acc)  # ... and dropped


def test_ewcpp_penalty_starts_at_the_boundary_and_the_fisher_sees_the_triplet_gradient_alone():
    m = make_method('ewcpp', 'methods.ewcpp.alpha=1.0', 'methods.ewcpp.update_every=1')
    m.begin_env(1)
    stream(m, 1, 10)
    batch = m.make_batch()
    m.model.eval()
    assert m.regularizers(batch, m.forward(batch.images)) == {}  # no theta* before the first boundary
    m.end_env(1)
    assert max(float(f.max()) for f in m.importance) == pytest.approx(1.0)
    assert reg(m, batch, 'ewc') == 0.0  # at theta*
    m.begin_env(2)
    stream(m, 2, 6)
    with torch.no_grad():  # drift further from theta*, so that the penalty's gradient is large
        for p in m.params:
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))
    batch = m.make_batch()
    g = current_gradient(m, batch)
    pull = torch.cat([(2 * m.hp['weight'] * f * (p.detach() - a)).reshape(-1)
                      for p, f, a in zip(m.params, m.importance, m.anchor)])
    seen, step = {}, m.opt.step

    def capture(*args, **kwargs):  # the gradient Adam receives
        seen['g'] = torch.cat([p.grad.reshape(-1).clone() for p in m.params])
        return step(*args, **kwargs)
    m.opt.step = capture
    logs = m.train_step(batch)
    assert logs['ewc'] > 1e-3
    fisher = torch.cat([f.reshape(-1) for f in m.fisher.fisher])  # alpha = 1, every step: F = g^2
    assert torch.allclose(fisher, g ** 2, rtol=1e-3, atol=1e-12)
    # the applied gradient is the triplet loss's plus the penalty's 2 * weight * F_hat * (theta - theta*)
    assert torch.allclose(seen['g'], g + pull, rtol=1e-4, atol=1e-8)
    assert not torch.allclose(seen['g'], g, rtol=1e-3, atol=1e-8)


# ---- A-GEM ----

def test_project_gradient_removes_the_conflict_and_keeps_agreeing_gradients():
    g = torch.tensor([1.0, 2.0, -1.0])
    g_ref = torch.tensor([-1.0, 0.0, 1.0])  # g . g_ref = -2, |g_ref|^2 = 2
    out, projected = project_gradient(g, g_ref)
    assert projected and torch.allclose(out, torch.tensor([0.0, 2.0, 0.0]))
    assert float(out @ g_ref) >= 0
    same, projected = project_gradient(g, -g_ref)
    assert not projected and torch.equal(same, g)
    with pytest.raises(ValueError, match='flat'):
        project_gradient(g.reshape(3, 1), g_ref.reshape(3, 1))


@pytest.mark.parametrize('conflict', [True, False])
def test_agem_step_applies_the_projected_gradient(conflict):
    m = after_first_env('agem')
    batch = m.make_batch()
    g = current_gradient(m, batch)
    r = torch.randn(g.shape, generator=torch.Generator().manual_seed(0)) * g.norm() / math.sqrt(g.numel())
    g_ref = (-g if conflict else g) + r
    assert (float(g @ g_ref) < 0) == conflict
    m.reference_gradient = lambda: g_ref.clone()
    before = dict(m.counters)
    m.train_step(batch)
    applied = m.flat_grad()  # Adam leaves the gradients it stepped with in p.grad
    expected = g - (g @ g_ref) / (g_ref @ g_ref) * g_ref if conflict else g
    assert torch.allclose(applied, expected, rtol=1e-4, atol=1e-7 * float(g.abs().max()))
    assert float(applied @ g_ref) >= -1e-5 * float(applied.norm() * g_ref.norm())
    assert m.counters['projected_steps'] == before['projected_steps'] + conflict
    assert m.counters['reference_steps'] == before['reference_steps'] + 1


def test_a_counter_added_since_a_checkpoint_starts_at_zero_when_it_loads():
    """A-GEM's state from before it counted its projected steps: the counters it lacks start at 0, the others
    keep their values."""
    m = after_first_env('agem')
    sd = m.state_dict()
    sd['counters'] = {k: v for k, v in sd['counters'].items() if k not in ('reference_steps', 'projected_steps')}
    fresh = make_method('agem')
    fresh.load_state_dict(sd)
    assert fresh.counters == {**m.counters, 'reference_steps': 0, 'projected_steps': 0}
    assert fresh.counters['frames'] == 6
    fresh.train_step(fresh.make_batch())  # counts on from there
    assert fresh.counters['reference_steps'] == 1


def test_agem_reference_batch_comes_from_the_memory():
    """g_ref is the triplet-loss gradient of a batch of memory anchors (stored partners as positives), drawn
    from the memory pool, not the current batch."""
    m = after_first_env('agem', n2=30)  # 40 frames: the reservoir of 12 pairs no longer holds every pair
    captured, mine = [], m.mine

    def spy(pool, anchors, source, **kwargs):
        captured.append((pool, anchors, source, mine(pool, anchors, source, **kwargs)))
        return captured[-1][3]

    m.mine = spy
    g_ref = m.reference_gradient()
    assert g_ref is not None and g_ref.shape == (sum(p.numel() for p in m.params),) and g_ref.abs().sum() > 0
    (pool, anchors, source, ref), = captured
    stm = m.stm_items()
    assert source == 'stm' and np.array_equal(pool.frame_id, stm.frame_id)
    assert len(set(anchors.tolist())) == len(anchors) == min(m.hp['ref_batch'] or m.ocl['batch_size'], len(stm))
    torch.testing.assert_close(g_ref, current_gradient(m, ref), rtol=1e-5, atol=1e-7)


# ---- LwF and InCloud: teachers and distillation losses ----

def test_kl_distillation_by_hand():
    old = torch.tensor([[0.0, 1.0], [2.0, 0.0]])
    new = torch.tensor([[0.0, 0.0], [1.0, 1.0]])
    p = torch.softmax(old / 2, dim=1)  # T = 2
    q = torch.softmax(new / 2, dim=1)
    expected = float((p * (p.log() - q.log())).sum() / 2)
    assert float(kl_distillation(new, old, 2.0)) == pytest.approx(expected, rel=1e-6)
    assert float(kl_distillation(old, old, 2.0)) == pytest.approx(0.0, abs=1e-7)


def test_angle_potential_of_three_points_by_hand():
    z = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    psi = angle_potentials(z)
    h = 1 / math.sqrt(2)
    expected = torch.tensor([[[0, 0, 0], [0, 1, 0], [0, 0, 1]],   # i = 0: e01 = (1, 0), e02 = (0, 1)
                             [[1, 0, h], [0, 0, 0], [h, 0, 1]],   # i = 1: e10 = (-1, 0), e12 = (-1, 1)/sqrt2
                             [[1, h, 0], [h, 1, 0], [0, 0, 0]]],  # i = 2: e20 = (0, -1), e21 = (1, -1)/sqrt2
                            dtype=torch.float32)
    assert torch.allclose(psi, expected, atol=1e-6)


def test_angular_distillation_by_hand():
    old = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    new = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    # Only psi(1,0,2) = psi(1,2,0) (1/sqrt2 -> 1/sqrt5) and psi(2,0,1) = psi(2,1,0) (1/sqrt2 -> 2/sqrt5) move.
    m = 2e-4
    terms = [0.5 * (1 / math.sqrt(2) - 1 / math.sqrt(5)) ** 2 - m, 0.5 * (1 / math.sqrt(2) - 2 / math.sqrt(5)) ** 2 - m]
    assert float(angular_distillation(new, old, m)) == pytest.approx(sum(terms) / 2, rel=1e-5)
    assert float(angular_distillation(old, old, m)) == 0.0


def test_a_frame_twice_in_the_batch_adds_no_angle_even_with_round_off():
    """A replayed frame can sit in the batch twice; the two copies' descriptors may differ by round-off (GPU,
    bf16). Their difference must count as none, as when they are equal, not as a random direction."""
    g = torch.Generator().manual_seed(0)
    old = F.normalize(torch.randn(6, 64, generator=g), dim=1)
    new = F.normalize(old + 0.05 * torch.randn(6, 64, generator=g), dim=1)
    twice_old, twice_new = torch.cat([old, old[:1]]), torch.cat([new, new[:1]])
    exact = angular_distillation(twice_new, twice_old, 2e-4)
    noisy_new = twice_new.clone()
    noisy_new[-1] += 1e-6 * torch.randn(64, generator=g)  # ~1e-5 / sqrt(64) per entry: the round-off scale
    noisy = angular_distillation(noisy_new, twice_old, 2e-4)
    assert float(noisy) == pytest.approx(float(exact), rel=1e-4)  # F.normalize alone: 13x larger here
    psi = angle_potentials(noisy_new)
    assert psi[0, -1].abs().max() == 0 and psi[-1, 0].abs().max() == 0


@pytest.mark.parametrize('name, term', [('lwf', 'lwf'), ('incloud', 'incloud')])
@pytest.mark.parametrize('train_mode', [True, False])
def test_distillation_is_zero_for_identical_networks_and_positive_after_a_perturbation(name, term, train_mode):
    m = make_method(name)
    m.begin_env(1)
    images = np.stack([f.image for f in loop_frames(1, 6, seed=3)])
    batch = TripletBatch(items=make_items(np.zeros(6), images=images, image_shape=(S, S)), anchor=np.array([0]),
                         positive=np.array([1]), negatives=np.array([[2, 3]]), valid=np.ones((1, 2), bool),
                         source=np.array(['stm']), branch=np.array([2], np.int8))
    m.model.train(train_mode)  # the teacher follows the student's mode: batch statistics in train mode
    assert reg(m, batch, term) == pytest.approx(0.0, abs=1e-12)
    with torch.no_grad():
        for p in m.model.parameters():
            p.mul_(1 + 0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
    assert reg(m, batch, term) > 1e-6


@pytest.mark.parametrize('name, loss, second, value', [('lwf', kl_distillation, 'temperature', 0.5),
                                                        ('incloud', angular_distillation, 'margin', 1e-4)])
def test_distillation_term_is_its_configured_weight_times_its_loss(name, loss, second, value):
    """The term is methods.<name>.weight times the distillation loss at the configured temperature (LwF) or
    margin (InCloud), here non-default values, so that neither can be dropped or swapped for a constant."""
    m = make_method(name, f'methods.{name}.weight=7.0', f'methods.{name}.{second}={value}')
    m.begin_env(1)
    images = np.stack([f.image for f in loop_frames(1, 6, seed=3)])
    batch = TripletBatch(items=make_items(np.zeros(6), images=images, image_shape=(S, S)), anchor=np.array([0]),
                         positive=np.array([1]), negatives=np.array([[2, 3]]), valid=np.ones((1, 2), bool),
                         source=np.array(['stm']), branch=np.array([2], np.int8))
    with torch.no_grad():
        for p in m.model.parameters():
            p.mul_(1 + 0.3 * torch.randn(p.shape, generator=torch.Generator().manual_seed(2)))
        m.model.eval()  # one mode for student and teacher: the expected value below uses the same statistics
        m.teacher.eval()
        student = m.forward(batch.images)
        teacher = m.teacher(network_input(batch.images, m.device, m.cfg['channels_last'])).float()
        expected = 7.0 * float(loss(student, teacher, value))
        other = 7.0 * float(loss(student, teacher, value / 2))
    assert float(m.regularizers(batch, student)[name]) == pytest.approx(expected, rel=1e-5)
    assert expected > 1e-6 and abs(expected - other) > 1e-4 * expected  # the second setting shows beyond rel=1e-5


@pytest.mark.parametrize('name, term', [('lwf', 'lwf'), ('incloud', 'incloud')])
def test_distillation_term_is_zero_at_the_first_step_of_an_environment(name, term):
    # Student == teacher right after the boundary: the term measures drift, so it starts at exactly 0
    # (with the teacher in eval mode it was 0.83 for InCloud, from BatchNorm statistics alone).
    m = after_first_env(name, n2=0)
    logs = {}
    for f in loop_frames(2, 8, seed=0):
        if (logs := m.observe([f])):
            break
    assert logs[term] == 0.0
    later = [m.observe([f]).get(term, 0.0) for f in loop_frames(2, 8, seed=0, start=8)]
    assert max(later) > 0  # once the weights have moved


@pytest.mark.parametrize('name', ['lwf', 'incloud'])
def test_teacher_is_a_frozen_copy_taken_at_each_boundary(name):
    m = make_method(name)
    m.begin_env(1)
    assert torch.equal(flat_params(m.teacher), flat_params(m.model))
    snapshot = {k: v.clone() for k, v in m.teacher.state_dict().items()}
    stream(m, 1, 10)
    assert not m.teacher.training and not any(p.requires_grad for p in m.teacher.parameters())
    assert all(torch.equal(v, snapshot[k]) for k, v in m.teacher.state_dict().items())  # BN buffers too
    assert not torch.equal(flat_params(m.teacher), flat_params(m.model))
    m.end_env(1)
    m.begin_env(2)
    assert torch.equal(flat_params(m.teacher), flat_params(m.model))


# ---- InCloud's balanced memory ----

def _pair(env: int, i: int) -> Items:
    return make_items(np.zeros(2), times=[i, i], env=[env, env], frame_id=[2 * i, 2 * i + 1], partner=[1, 0],
                      image_shape=(2, 2))


def fill_balanced(seed: int) -> tuple[BalancedPairMemory, list[list[int]]]:
    mem = BalancedPairMemory(512, (2, 2), 1, np.random.default_rng(seed))  # 256 pairs, as InCloud's scripts
    counts = []
    for env in range(4):
        for i in range(400):
            mem.add_pair(_pair(env, i))
        counts.append(sorted(np.bincount(mem.items.env[0::2]).tolist()))
    return mem, counts


def test_balanced_memory_gives_each_environment_an_equal_share():
    mem, counts = fill_balanced(0)
    assert counts == [[256], [128, 128], [85, 85, 86], [64, 64, 64, 64]]
    assert mem.n_offered == 1600 and mem.seen == {0: 400, 1: 400, 2: 400, 3: 400}
    times = mem.items.times[0::2][mem.items.env[0::2] == 3]
    assert times.max() >= 200  # reservoir within an environment: late pairs get in, not only the first 64
    again, _ = fill_balanced(0)
    assert np.array_equal(mem.items.times, again.items.times) and np.array_equal(mem.items.env, again.items.env)


@pytest.mark.parametrize('name', ['er', 'oclplace', 'lwf'])
def test_bf16_and_channels_last_steps_run_and_stay_close_to_fp32(name):
    # The GPU knobs (config `precision`, `channels_last`) on the CPU: bf16 autocast of every forward, NHWC
    # inputs; descriptors within cosine 0.99 of fp32 (bf16 keeps 8 bits of mantissa), finite losses.
    ref = make_method(name)
    low = make_method(name, 'precision=bf16', 'channels_last=true')
    low.model.to(memory_format=torch.channels_last)
    images = np.stack([f.image for f in loop_frames(1, 6, seed=4)])
    a, b = ref.embed(images), low.embed(images)
    assert b.dtype == np.float32 and float((a * b).sum(1).min()) > 0.99
    assert np.abs(a - b).max() > 1e-4  # bf16 round-off (~1e-3): autocast ran (NHWC alone moves ~1e-7)
    with torch.no_grad():  # the training forward too (train mode), not only embed
        gap = (ref.forward(images) - low.forward(images)).abs().max()
    assert gap > 1e-4
    low.begin_env(1)
    logs = [low.observe([f]) for f in loop_frames(1, 10, seed=0)]
    assert any('triplet' in log for log in logs)
    assert all(math.isfinite(v) for log in logs for v in log.values())


def test_set_precision_sets_both_tf32_flags():
    from models.bevplace import set_precision
    old = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    try:
        set_precision('tf32')
        assert torch.backends.cuda.matmul.allow_tf32 and torch.backends.cudnn.allow_tf32
        set_precision('fp32')  # cuDNN's own default is TF32 on: 'fp32' must turn it off
        assert not torch.backends.cuda.matmul.allow_tf32 and not torch.backends.cudnn.allow_tf32
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = old


def test_stm_counters_count_writes_replacements_and_drops_of_the_reservoir():
    """Frames 1 m apart pair with their predecessor: 39 pairs from 40 frames offered to a 12-pair reservoir.
    The first 12 are written, each later one replaces a stored pair or is dropped; the pairs now stored that
    came after the fill are at most the replacements."""
    m = make_method('er')  # memory.size 24: 12 pairs
    m.begin_env(1)
    stream(m, 1, 40)
    c = m.counters
    assert c['frames'] == 40 and c['pairs_formed'] == 39 and m.stm.capacity_pairs == 12
    assert c['stm_written'] == 12 and c['stm_replaced'] + c['stm_dropped'] == 27
    assert c['stm_replaced'] > 0 and c['stm_dropped'] > 0
    newest = m.stm.items.frame_id.reshape(-1, 2).max(axis=1)  # the newer frame of each stored pair
    assert 0 < np.count_nonzero(newest > 12) <= c['stm_replaced']
