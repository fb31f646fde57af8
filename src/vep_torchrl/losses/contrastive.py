"""The VEP authors' margin pair loss (pytorch-metric-learning ``ContrastiveLoss()``; docs/reference.md, The authors' code)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

from .base import EmbeddingLoss

__all__ = ["ContrastiveLoss"]


class ContrastiveLoss(EmbeddingLoss):
    """Margin loss over all pairs of a batch of L2-normalised embeddings.

    As the authors ran it (``pos_margin=0``, ``neg_margin=1``, Euclidean distance, hinges
    not squared): the anchors and positives of one sample share a label, each negative has
    a label of its own. Positive pairs contribute ``max(0, d - pos_margin)``, negative pairs
    ``max(0, neg_margin - d)``; each kind is averaged over its non-zero terms, and the two
    averages are added. Takes ``[B, 3]`` triplets or the temporal sampler's ``[B, S, 3]``.
    """

    def __init__(self, encoder, *, pos_margin: float = 0.0, neg_margin: float = 1.0):
        super().__init__(encoder)
        self.pos_margin = float(pos_margin)
        self.neg_margin = float(neg_margin)

    @staticmethod
    def _mean_nonzero(terms: torch.Tensor) -> torch.Tensor:
        count = (terms > 0).sum()
        return terms.sum() / count.clamp_min(1)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        z = self.embed(tensordict, 3)
        b = z.shape[0]
        z = F.normalize(z.reshape(b, -1, 3, z.shape[-1]), dim=-1)  # [B, S, 3, D]
        s = z.shape[1]
        matched = z[:, :, :2].reshape(b * s * 2, -1)  # anchors and positives
        negatives = z[:, :, 2].reshape(b * s, -1)
        embeddings = torch.cat([matched, negatives])
        labels = torch.cat([torch.arange(b).repeat_interleave(2 * s), b + torch.arange(b * s)]).to(z.device)
        dist = torch.cdist(embeddings, embeddings)
        same = labels[:, None] == labels[None, :]
        off_diagonal = ~torch.eye(len(labels), dtype=torch.bool, device=z.device)
        pos = (dist - self.pos_margin).clamp_min(0)[same & off_diagonal]
        neg = (self.neg_margin - dist).clamp_min(0)[~same]
        loss_pos, loss_neg = self._mean_nonzero(pos), self._mean_nonzero(neg)
        return TensorDict(
            {"loss_positive_pairs": loss_pos, "loss_negative_pairs": loss_neg}, batch_size=[]
        )
