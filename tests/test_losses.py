"""Lazy triplet loss (Eq. 17) on hand-computed triplets."""
import pytest
import torch

from models.losses import active_share, lazy_triplet_loss


def t(*rows):
    """(len(rows), ...) float64 tensor: t(a, b) stacks descriptors a and b."""
    return torch.tensor(rows, dtype=torch.float64)


def test_single_triplet_hand_computed():
    q, p, n = t([0.0, 0.0]), t([0.3, 0.4]), t([[0.6, 0.8]])
    # |q-p| = 0.5, |q-n| = 1.0: 0.3 + 0.5 - 1.0 < 0 -> 0; with margin 0.7: 0.2
    assert lazy_triplet_loss(q, p, n).item() == 0.0
    assert lazy_triplet_loss(q, p, n, margin=0.7).item() == pytest.approx(0.2)


def test_k3_takes_the_hardest_negative_and_averages_rows():
    q = t([0.0, 0.0], [0.0, 0.0])
    p = t([0.3, 0.4], [0.0, 0.1])                        # |q-p| = 0.5, 0.1
    n = t([[1.0, 0.0], [0.0, 0.6], [0.3, 0.0]],          # 1.0, 0.6, 0.3 -> terms 0, 0.2, 0.5
          [[2.0, 0.0], [0.0, 3.0], [0.0, 0.5]])          # 2.0, 3.0, 0.5 -> terms 0, 0, 0
    loss = lazy_triplet_loss(q, p, n)
    assert loss.item() == pytest.approx((0.5 + 0.0) / 2)
    # plain L2, not squared: squared distances would give 0.3 + 0.25 - 0.09 = 0.46 for row 0
    assert loss.item() != pytest.approx((0.46 + 0.0) / 2)


def test_masked_negatives_and_rows_without_negatives():
    q = t([0.0, 0.0], [0.0, 0.0])
    p = t([0.3, 0.4], [0.3, 0.4])
    n = t([[0.3, 0.0], [0.0, 0.6]], [[0.3, 0.0], [0.0, 0.6]])
    mask = torch.tensor([[False, True], [False, False]])
    # row 0: the hardest negative (0.3 away, term 0.5) is masked; the other gives 0.3 + 0.5 - 0.6 = 0.2
    # row 1: no valid negative -> 0
    assert lazy_triplet_loss(q, p, n, neg_mask=mask).item() == pytest.approx(0.1)
    assert lazy_triplet_loss(q, p, n).item() == pytest.approx(0.5)


def test_identical_descriptors_give_margin_and_finite_gradients():
    z = torch.nn.functional.normalize(torch.randn(4, 8, generator=torch.Generator().manual_seed(0)), dim=1)
    q = z.clone().requires_grad_()
    p = z.clone().requires_grad_()
    n = z[:, None].repeat(1, 3, 1).requires_grad_()
    loss = lazy_triplet_loss(q, p, n)
    assert loss.item() == pytest.approx(0.3)
    loss.backward()
    for g in (q.grad, p.grad, n.grad):
        assert torch.isfinite(g).all()


def test_gradient_direction():
    q = t([0.0, 0.0]).requires_grad_()
    p, n = t([0.5, 0.0]), t([[0.0, 0.4]])
    lazy_triplet_loss(q, p, n).backward()  # 0.3 + 0.5 - 0.4 > 0: pulls q towards p, away from n
    torch.testing.assert_close(q.grad, t([-1.0, 1.0]))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match='n \\(B, K, D\\)'):
        lazy_triplet_loss(torch.zeros(2, 4), torch.zeros(2, 4), torch.zeros(2, 4))
    with pytest.raises(ValueError, match='neg_mask'):
        lazy_triplet_loss(torch.zeros(2, 4), torch.zeros(2, 4), torch.zeros(2, 3, 4), neg_mask=torch.ones(2, 3))


def test_active_share_counts_triplets_with_a_loss():
    # row 0: 0.3 + 0.5 - 1.0 < 0 (inactive); row 1: the positive is farther than the negative (active)
    q, p = t([0.0, 0.0], [0.0, 0.0]), t([0.3, 0.4], [1.0, 0.0])
    n = t([[0.6, 0.8]], [[0.5, 0.0]])
    assert active_share(q, p, n, margin=0.3) == 0.5
    assert active_share(q, p, n, margin=0.6) == 1.0  # row 0: 0.6 + 0.5 - 1.0 > 0
