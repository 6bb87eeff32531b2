"""lwf: Learning without Forgetting (Li & Hoiem 2017, paper [26], Sec. V-C) for a global-descriptor network.

Training data and memory are finetune's (the STM holds only the current environment: LwF stores nothing of
the past). The old model's outputs on the new data are soft targets. A place-recognition network has no
class logits, so the soft targets are the descriptors themselves, as in InCloud's LwF (`losses/inc_loss.py`,
reused by MICL): with f_new = f(x) from the network being trained and f_old from a frozen teacher, on every
image x of the training batch (anchors, positives and negatives, B_u of them),

    L_lwf = lambda * (1 / B_u) * sum_x KL( softmax(f_old(x) / T) || softmax(f_new(x) / T) ),

the softmax taken over the D descriptor dimensions, `batchmean` reduction, no T^2 factor;
L = L_triplet (Eq. 17) + L_lwf. lambda = methods.lwf.weight, T = methods.lwf.temperature.

Teacher: a deep copy of the network taken at each environment boundary (begin_env; run_ocl.py calls it for
env >= 1, so the offline model is the first teacher), with requires_grad False. It runs in the student's
mode: during a training step both normalise with the batch's BatchNorm statistics, so the term is exactly
0 until the student's weights move and then measures their drift. (A teacher in eval mode against a student
in train mode differs by the batch-vs-running statistics alone: InCloud's term was 0.83 against a triplet
loss of 0.33 at the first step of an environment.) Its BatchNorm layers do not track statistics, so its
running statistics never move: InCloud's released code leaves its "frozen" model in train mode, where they
would.

Scale note: on unit-norm descriptors the softmax over D dims is almost uniform, and the KL is about
|f_new - f_old|^2 / (2 T^2 D); the term is weak for large D unless lambda grows accordingly.
"""
from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as F

from memory.batches import TripletBatch
from methods.finetune import FineTune
from models.bevplace import autocast, network_input


def frozen_copy(model: torch.nn.Module) -> torch.nn.Module:
    """A deep copy with every parameter's requires_grad False whose BatchNorm layers do not track running
    statistics: a teacher that never changes, in eval mode (running statistics) or in train mode (the
    batch's statistics, with no buffer update)."""
    teacher = copy.deepcopy(model).eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
        p.grad = None  # deepcopy copies the student's last gradients too
    for m in teacher.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.track_running_stats = False  # buffers kept (eval mode uses them), never updated
    return teacher


def kl_distillation(new: torch.Tensor, old: torch.Tensor, temperature: float) -> torch.Tensor:
    """KL(softmax(old / T) || softmax(new / T)) over the last dim of (B, D) descriptors, summed over D and
    averaged over B (`batchmean`); 0 iff new == old. Gradients flow into `new` only."""
    if new.shape != old.shape or new.dim() != 2:
        raise ValueError(f'kl_distillation: new and old must be (B, D) alike, got {tuple(new.shape)}, '
                         f'{tuple(old.shape)}')
    if temperature <= 0:
        raise ValueError(f'kl_distillation: temperature must be > 0, got {temperature}')
    # float64 and both sides as log-probabilities (log_target): the KL of near-uniform softmaxes over D dims
    # is ~1e-7, the size of float32 rounding, which would otherwise make it noisy and even negative.
    log_q = F.log_softmax(new.double() / temperature, dim=1)
    log_p = F.log_softmax(old.detach().double() / temperature, dim=1)
    return F.kl_div(log_q, log_p, reduction='batchmean', log_target=True).to(new.dtype)


class TeacherMixin:
    """A frozen teacher copied at every begin_env, saved in the method's extra state (lwf and incloud)."""

    teacher: torch.nn.Module | None = None
    # Method.relative_cost: the teacher's forward pass on every batch (v6: lwf 248 s, incloud 241 s, fine-tuning 201)
    relative_cost = 1.2

    def begin_env(self, env: int) -> None:
        super().begin_env(env)
        self.teacher = frozen_copy(self.model)

    def teacher_descriptors(self, images: np.ndarray) -> torch.Tensor:
        """(n, S, S) uint8 -> (n, D) descriptors of the teacher in the student's current mode, no grad."""
        with torch.no_grad():
            self.teacher.train(self.model.training)
            try:
                with autocast(self.device, self.cfg['precision']):
                    return self.teacher(network_input(images, self.device, self.cfg['channels_last'])).float()
            finally:
                self.teacher.eval()

    def extra_state(self) -> dict:
        return {'teacher': None if self.teacher is None else self.teacher.state_dict()}

    def load_extra_state(self, sd: dict) -> None:
        self.teacher = None
        if sd['teacher'] is not None:
            self.teacher = frozen_copy(self.model)
            self.teacher.load_state_dict(sd['teacher'])


class LwF(TeacherMixin, FineTune):
    name = 'lwf'

    def regularizers(self, batch: TripletBatch, z: torch.Tensor) -> dict:
        if self.teacher is None:
            return {}
        old = self.teacher_descriptors(batch.images)
        return {'lwf': self.hp['weight'] * kl_distillation(z, old, self.hp['temperature'])}
