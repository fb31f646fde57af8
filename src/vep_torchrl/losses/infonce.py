"""InfoNCE, paper Eq. 2 (Oord et al. 2018), with cosine similarity and in-batch negatives."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

from ..config_checks import check_number
from .base import EmbeddingLoss

__all__ = ["InfoNCELoss"]


class InfoNCELoss(EmbeddingLoss):
    """``-log( S(a_i, p_i) / sum_c S(a_i, c) )`` with ``S = exp(cos / temperature)`` (Eq. 2).

    The candidates ``c`` of anchor ``i`` are its positive, its own negative and, with
    ``in_batch=True`` (default), every other triplet's positive and negative: many
    negatives per anchor, the point of InfoNCE over Eq. 1. Returns ``loss_infonce`` and the
    share of anchors whose positive is their most similar candidate.

    Args:
        encoder: the :class:`~vep_torchrl.models.ImageEncoder` (any module mapping frames
            to embeddings); embeddings are L2-normalised before the cosine.
        temperature: divides the cosine similarities (> 0).
        in_batch: add the other triplets' positives and negatives to each anchor's
            candidates; ``False``: its own positive and negative only.

    Examples:
        One triplet of unit embeddings (an identity "encoder" takes them as its frames):
        ``cos(a, p) = 0.6`` and ``cos(a, n) = 0``, so at temperature 0.5 the loss is
        ``log(1 + exp(-1.2))``.

        >>> import math
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import InfoNCELoss
        >>> loss = InfoNCELoss(torch.nn.Identity(), temperature=0.5)
        >>> batch = TensorDict({"pixels": torch.tensor([[[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]]])}, [1, 3])
        >>> out = loss(batch)
        >>> round(out["loss_infonce"].item(), 4), round(math.log(1 + math.exp(-1.2)), 4)
        (0.2633, 0.2633)
        >>> out["accuracy"].item()
        1.0

        In-batch negatives: with the triplet twice, each anchor also meets the other copy's
        positive and negative, which doubles the denominator.

        >>> out = loss(torch.cat([batch, batch]))
        >>> round(out["loss_infonce"].item(), 4), round(math.log(2) + math.log(1 + math.exp(-1.2)), 4)
        (0.9564, 0.9564)
    """

    def __init__(self, encoder, *, temperature: float = 0.1, in_batch: bool = True):
        super().__init__(encoder)
        check_number("temperature", temperature, low=0, low_open=True)
        self.temperature = float(temperature)
        self.in_batch = bool(in_batch)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        z = F.normalize(self.embed(tensordict, 3), dim=-1)
        anchor, positive, negative = (t.reshape(-1, z.shape[-1]) for t in z.unbind(-2))
        if self.in_batch:
            candidates = torch.cat([positive, negative])  # [2B, D]: positive i sits at column i
            logits = anchor @ candidates.T / self.temperature
            target = torch.arange(anchor.shape[0], device=z.device)
        else:
            logits = torch.stack([(anchor * positive).sum(-1), (anchor * negative).sum(-1)], -1) / self.temperature
            target = torch.zeros(anchor.shape[0], dtype=torch.long, device=z.device)
        loss = F.cross_entropy(logits, target)
        accuracy = (logits.argmax(-1) == target).float().mean()
        return TensorDict({"loss_infonce": loss, "accuracy": accuracy.detach()}, batch_size=[])
