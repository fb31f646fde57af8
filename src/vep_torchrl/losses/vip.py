"""VIP's objective (Ma et al. 2023; ``facebookresearch/vip:vip/trainer.py``; docs/reference.md, Baselines)."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from ..config_checks import check_number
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

    Args:
        encoder: the :class:`~vep_torchrl.models.ImageEncoder` (any module mapping frames
            to embeddings).
        gamma: VIP's discount, in (0, 1).
        num_negatives: shuffled copies of the batch in the log term (>= 0).
        l1, l2: weights of the embeddings' L1 and L2 norms in ``loss_regularization``.
        eps: added inside the log.

    Examples:
        One tuple of 2-d embeddings (an identity "encoder" takes them as its frames), the
        goal at the origin: ``V(start) = -5``, ``V(t) = -2``, ``V(t + 1) = -1``. At gamma 0.5
        and without a ``"step"`` entry (reward -1) the advantage is ``-1 + 0.5 * -1 + 2 = 0.5``
        and ``loss_vip = 0.5 * 5 + log(exp(-0.5)) = 2``:

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import VIPLoss
        >>> loss = VIPLoss(torch.nn.Identity(), gamma=0.5, num_negatives=0)
        >>> frames = torch.tensor([[[3.0, 4.0], [0.0, 0.0], [0.0, 2.0], [0.0, 1.0]]])  # start, goal, t, t + 1
        >>> batch = TensorDict({"pixels": frames}, [1, 4])
        >>> out = loss(batch)
        >>> round(out["loss_vip"].item(), 4), out["value_start"].item()
        (2.0, -5.0)
        >>> # l1 * mean L1 norm (7 + 0 + 2 + 1) / 4 + l2 * mean L2 norm (5 + 0 + 2 + 1) / 4
        >>> round(out["loss_regularization"].item(), 4), round(1e-3 * 10 / 4 + 1e-3 * 8 / 4, 4)
        (0.0045, 0.0045)

        On :class:`~vep_torchrl.VIPSampler` tuples of toy frames:

        >>> from vep_torchrl import ConvEncoder, VIPSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=1, episodes_per_task=3)
        >>> rb = data.as_replay_buffer(VIPSampler(), batch_size=8, generator=torch.Generator().manual_seed(0))
        >>> _ = torch.manual_seed(0)  # the encoder's weights and the shuffles
        >>> out = VIPLoss(ConvEncoder(embed_dim=8))(rb.sample())
        >>> out["loss_vip"].shape, bool(out["loss_vip"].isfinite())
        (torch.Size([]), True)
    """

    def __init__(self, encoder, *, gamma: float = 0.98, num_negatives: int = 3, l1: float = 1e-3, l2: float = 1e-3, eps: float = 1e-8):
        super().__init__(encoder)
        if not 0.0 < gamma < 1.0:
            raise ValueError(f"gamma must lie in (0, 1), got {gamma}.")
        if num_negatives < 0:
            raise ValueError(f"num_negatives must be >= 0, got {num_negatives}.")
        for name, value in (("l1", l1), ("l2", l2), ("eps", eps)):
            check_number(name, value, low=0)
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
