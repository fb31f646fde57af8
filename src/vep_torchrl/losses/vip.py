"""VIP's objective (Ma et al. 2023; ``facebookresearch/vip:vip/trainer.py``; docs/reference.md, Baselines)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from .base import EmbeddingLoss

__all__ = ["VIPLoss"]


class VIPLoss(EmbeddingLoss):
    """VIP's implicit value loss on ``(start, goal, t, t + 1)`` tuples from :class:`VIPSampler`.

    With ``V(x) = -||e_x - e_goal||_2`` and reward ``r = (t == goal) - 1``::

        loss_vip = (1 - gamma) * mean(-V(start)) + log(eps + mean(exp(-(r + gamma * V(t+1) - V(t)))))

    where the mean in the log also runs over ``num_negatives`` copies of the batch with
    ``(t, t + 1)`` shuffled across tuples (reward -1), as VIP does; plus
    ``loss_regularization = l1 * mean ||e||_1 + l2 * mean ||e||_2`` of the embeddings.
    Defaults are VIP's: gamma 0.98, eps 1e-8, 3 negatives, l1 = l2 = 1e-3.
    Shuffles use the global torch generator (seed it, e.g. ``torch.manual_seed``).
    """

    def __init__(self, encoder, *, gamma: float = 0.98, num_negatives: int = 3, l1: float = 1e-3, l2: float = 1e-3, eps: float = 1e-8):
        super().__init__(encoder)
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must lie in (0, 1), got {gamma}.")
        if num_negatives < 0:
            raise ValueError(f"num_negatives must be >= 0, got {num_negatives}.")
        self.gamma, self.num_negatives, self.l1, self.l2, self.eps = float(gamma), int(num_negatives), float(l1), float(l2), float(eps)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        e = self.embed(tensordict, 4)
        start, goal, t, t1 = e.unbind(-2)
        step = tensordict.get("step") if "step" in tensordict.keys() else None
        if step is not None:
            reward = (step[:, 2] == step[:, 1]).float() - 1.0
        else:
            reward = torch.full(start.shape[:1], -1.0, device=e.device)

        def value(x: torch.Tensor) -> torch.Tensor:
            return -(x - goal).norm(dim=-1)

        terms = [reward + self.gamma * value(t1) - value(t)]
        for _ in range(self.num_negatives):
            perm = torch.randperm(start.shape[0], device=e.device)
            terms.append(-1.0 + self.gamma * value(t1[perm]) - value(t[perm]))
        advantage = torch.cat(terms)
        loss_vip = (1 - self.gamma) * (-value(start)).mean() + torch.log(self.eps + torch.exp(-advantage).mean())
        reg = self.l1 * e.norm(p=1, dim=-1).mean() + self.l2 * e.norm(dim=-1).mean()
        return TensorDict({"loss_vip": loss_vip, "loss_regularization": reg, "value_start": value(start).mean().detach()}, batch_size=[])
