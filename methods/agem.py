"""agem: Averaged Gradient Episodic Memory (Chaudhry et al. 2019, paper [28], Sec. V-C).

Memory: er's reservoir of pairs over the whole stream (the episodic memory). One optimiser step:
1. g_ref: gradient of the lazy triplet loss (Eq. 17) on a memory batch of methods.agem.ref_batch anchors
   drawn uniformly from the memory, positive = the stored partner, negatives mined inside the memory. The
   memory stores pairs, so the reference loss has positives and g_ref is not trivially zero.
   The memory is the reservoir over the whole stream, the current environment included: online there is
   no task end at which to fill it, and a reservoir is the online form of episodic memory (the original,
   facebookresearch/agem, fills its memory at each task end, so g_ref sees only earlier tasks). In the
   first online environment every reference anchor is therefore current data, and g_ref protects what was
   learned earlier in the same stream.
2. g: gradient of the triplet loss on the current batch, at the same parameters: the newest ocl.batch_size
   pairs of the stream (Method.recent), negatives mined from current pairs + memory, as er does.
3. Projection, with g and g_ref flattened over all parameters:
       if g . g_ref < 0:  g <- g - (g . g_ref / g_ref . g_ref) g_ref,   else g unchanged,
   so the applied step never increases the memory loss to first order.
4. Adam step with the (projected) g.
The steps that had a reference and those of them that were projected are mechanism counters
(`reference_steps`, `projected_steps`, per environment in results.json); their ratio in the current
environment is logged as `agem_projected`.
Both forward passes run in train mode, so the memory batch also moves the BatchNorm running statistics.
"""
from __future__ import annotations

import torch

from memory.batches import TripletBatch
from methods.base import COUNTERS
from methods.er import ER
from models.losses import lazy_triplet_loss


def project_gradient(g: torch.Tensor, g_ref: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """A-GEM's projection of a flat gradient g (P,) against g_ref (P,); returns (g_tilde, projected)."""
    if g.shape != g_ref.shape or g.dim() != 1:
        raise ValueError(f'project_gradient: g and g_ref must be flat and alike, got {tuple(g.shape)}, '
                         f'{tuple(g_ref.shape)}')
    dot = torch.dot(g, g_ref)
    if dot >= 0:
        return g, False
    return g - (dot / torch.dot(g_ref, g_ref)) * g_ref, True


class AGEM(ER):
    name = 'agem'
    relative_cost = 1.6  # a reference gradient on a memory batch before every step (v6: 318 s, fine-tuning 201)
    counter_names = (*COUNTERS, 'reference_steps', 'projected_steps')

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        self.g_ref: torch.Tensor | None = None  # (P,) reference gradient of the step in progress

    def make_batch(self) -> TripletBatch | None:
        return self.mixed_batch(self.ocl['batch_size'], 0)

    def train_step(self, batch: TripletBatch) -> dict:
        self.g_ref = self.reference_gradient()
        logs = super().train_step(batch)  # backward on the current batch, then adjust_gradients, then step
        if self.counters['reference_steps']:
            logs['agem_projected'] = self.counters['projected_steps'] / self.counters['reference_steps']
        return logs

    def reference_gradient(self) -> torch.Tensor | None:
        """Flat gradient (P,) of the triplet loss on a memory batch; None while the memory cannot form one."""
        pool = self.stm_items()
        if pool is None:
            return None
        n = min(self.hp['ref_batch'] or self.ocl['batch_size'], len(pool))
        ref = self.mine(pool, self.rng.choice(len(pool), size=n, replace=False), 'stm')
        if ref is None:
            return None
        self.model.train()
        z = self.forward(ref.images)  # (U, D)
        loss = lazy_triplet_loss(z[ref.anchor], z[ref.positive], z[ref.negatives], margin=self.mem['margin'],
                                 neg_mask=torch.from_numpy(ref.valid).to(z.device))
        self.opt.zero_grad()
        loss.backward()
        g_ref = self.flat_grad()
        self.opt.zero_grad()
        return g_ref

    def flat_grad(self) -> torch.Tensor:
        return torch.cat([(torch.zeros_like(p) if p.grad is None else p.grad).reshape(-1) for p in self.params])

    @torch.no_grad()
    def adjust_gradients(self) -> None:
        if self.g_ref is None:
            return
        g, projected = project_gradient(self.flat_grad(), self.g_ref)
        self.counters['reference_steps'] += 1
        self.counters['projected_steps'] += int(projected)
        if projected:
            offset = 0
            for p in self.params:
                p.grad = g[offset:offset + p.numel()].view_as(p).clone()
                offset += p.numel()
