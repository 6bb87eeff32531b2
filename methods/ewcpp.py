"""ewcpp: EWC++ (Chaudhry et al. 2018, "Riemannian Walk", paper [27], Sec. V-C): EWC with an online Fisher.

Training data and memory are finetune's; EWC++ adds a quadratic penalty that anchors the parameters that
mattered for earlier environments. With theta the network's parameters (flattened over all tensors):

- Online Fisher (RWalk Eq. 10, facebookresearch/agem `model/model.py`). After every optimiser step the
  squared gradient g^2 of the *unregularised* triplet loss (Eq. 17) is accumulated; every `update_every`
  steps
      F <- alpha * mean(g^2 over those steps) + (1 - alpha) * F,
  which with update_every = 1 is avalanche RWalkPlugin's F_t = alpha g_t^2 + (1 - alpha) F_{t-1}. The
  running F is never reset at boundaries; the partial window (the g^2 summed since the last EMA update) is
  discarded at each boundary, as the official code (facebookresearch/agem) does at each task end, so an
  environment's first Fisher update holds only its own gradients.
- Boundary (end_env): F_hat = F / max_i F_i, the max over every parameter (avalanche RWalkPlugin; the
  official code's min-max scaling (F - F_min) / (F_max - F_min) differs only by F_min, ~0 for squared
  gradients), and theta* = theta.
- Penalty: L = L_triplet + lambda * sum_i F_hat_i (theta_i - theta*_i)^2 (no 1/2, as in the official
  code), lambda = methods.ewcpp.weight. There is no penalty before the first boundary.

The penalty's gradient is 2 lambda F_hat (theta - theta*), known in closed form, so g of the triplet loss
alone is recovered from the single backward pass as p.grad - 2 lambda F_hat (theta - theta*), without a
second backward.
"""
from __future__ import annotations

import torch

from memory.batches import TripletBatch
from methods.finetune import FineTune


def ewc_penalty(params: list[torch.Tensor], importance: list[torch.Tensor], anchor: list[torch.Tensor],
                weight: float) -> torch.Tensor:
    """weight * sum_i F_i (theta_i - theta*_i)^2 over aligned lists of tensors; 0 at theta = theta*."""
    return weight * sum(((p - a) ** 2 * f).sum() for p, f, a in zip(params, importance, anchor))


class OnlineFisher:
    """EMA of squared gradients, updated every `update_every` accumulated steps (see module docstring)."""

    def __init__(self, params: list[torch.Tensor], alpha: float, update_every: int):
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f'OnlineFisher: alpha must lie in (0, 1], got {alpha}')
        if update_every < 1:
            raise ValueError(f'OnlineFisher: update_every must be >= 1, got {update_every}')
        self.alpha, self.update_every = alpha, update_every
        self.fisher = [torch.zeros_like(p, memory_format=torch.contiguous_format) for p in params]
        self.acc = [torch.zeros_like(f) for f in self.fisher]  # sum of g^2 since the last EMA update
        self.n_acc = 0

    @torch.no_grad()
    def accumulate(self, grads: list[torch.Tensor]) -> None:
        for a, g in zip(self.acc, grads):
            a.add_(g ** 2)
        self.n_acc += 1
        if self.n_acc == self.update_every:
            for f, a in zip(self.fisher, self.acc):
                f.mul_(1.0 - self.alpha).add_(a, alpha=self.alpha / self.n_acc)
                a.zero_()
            self.n_acc = 0

    @torch.no_grad()
    def reset_window(self) -> None:
        """Drop the g^2 accumulated since the last EMA update (at an environment boundary)."""
        for a in self.acc:
            a.zero_()
        self.n_acc = 0

    @torch.no_grad()
    def normalised(self) -> list[torch.Tensor]:
        """F / max F (all zeros while F is still zero everywhere)."""
        top = max(float(f.max()) for f in self.fisher)
        return [f / top if top > 0 else f.clone() for f in self.fisher]

    def state_dict(self) -> dict:
        return {'fisher': [f.clone() for f in self.fisher], 'acc': [a.clone() for a in self.acc],
                'n_acc': self.n_acc}

    def load_state_dict(self, sd: dict) -> None:
        for dst, src in zip(self.fisher + self.acc, list(sd['fisher']) + list(sd['acc'])):
            dst.copy_(src)
        self.n_acc = int(sd['n_acc'])


class EWCpp(FineTune):
    name = 'ewcpp'

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.fisher = OnlineFisher(self.params, self.hp['alpha'], self.hp['update_every'])
        self.importance: list[torch.Tensor] | None = None  # F_hat of the last boundary
        self.anchor: list[torch.Tensor] | None = None      # theta* of the last boundary

    def end_env(self, env: int) -> None:
        super().end_env(env)
        self.fisher.reset_window()
        self.importance = self.fisher.normalised()
        self.anchor = [p.detach().clone() for p in self.params]

    def regularizers(self, batch: TripletBatch, z: torch.Tensor) -> dict:
        # Logged only (detached): its exact gradient is added in adjust_gradients, after the Fisher has read the
        # triplet-loss gradient alone (subtracting a large penalty gradient in float32 would lose precision).
        if self.anchor is None:
            return {}
        return {'ewc': ewc_penalty(self.params, self.importance, self.anchor, self.hp['weight']).detach()}

    @torch.no_grad()
    def adjust_gradients(self) -> None:
        grads = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in self.params]
        self.fisher.accumulate(grads)  # the triplet loss's gradient: the penalty is not in the graph
        if self.anchor is not None:  # d/dtheta of weight * sum F (theta - theta*)^2
            for p, f, a in zip(self.params, self.importance, self.anchor):
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                p.grad.add_(2.0 * self.hp['weight'] * f * (p - a))

    def extra_state(self) -> dict:
        return {'fisher': self.fisher.state_dict(), 'importance': self.importance, 'anchor': self.anchor}

    def load_extra_state(self, sd: dict) -> None:
        self.fisher.load_state_dict(sd['fisher'])
        device = self.params[0].device
        self.importance = None if sd['importance'] is None else [t.to(device) for t in sd['importance']]
        self.anchor = None if sd['anchor'] is None else [t.to(device) for t in sd['anchor']]
