"""finetune: the lower bound of Table II (paper Sec. V-C, "Fine-tuning").

"We only use short-term memory with reservoir sampling based consolidation ... We also enable the negative
mining." Each optimiser step draws ocl.batch_size anchors uniformly from the short-term memory (STM), takes
each anchor's stored partner as its positive and mines its memory.negatives hardest negatives inside the STM
(Method.make_batch), then one Adam step on the lazy triplet loss (Eq. 17).

What makes it forget: the STM is emptied at every environment boundary (begin_env), so it only ever holds
pairs of the current environment (a reservoir over that environment's stream) and nothing of the earlier
ones is rehearsed. LwF and EWC++ add their regularisers on top of exactly this training signal.
"""
from __future__ import annotations

from memory.short_term import ShortTermMemory
from methods.base import Method


class FineTune(Method):
    name = 'finetune'

    def begin_env(self, env: int) -> None:
        super().begin_env(env)
        # A fresh reservoir (its offer counter restarts too), so it samples the new environment uniformly.
        self.stm = ShortTermMemory(self.stm.capacity_items, self.stm.image_shape, self.stm.desc_dim, self.rng)
