"""Triplet loss, paper Eq. 1 (Schroff et al. 2015): the loss of VEP and its baselines but VIP."""

from __future__ import annotations

from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase

from .base import EmbeddingLoss

__all__ = ["TripletLoss", "pair_distance"]


def pair_distance(a: torch.Tensor, b: torch.Tensor, distance: str) -> torch.Tensor:
    """Distance of paired embeddings along the last dimension."""
    if distance == "squared_euclidean":
        return (a - b).pow(2).sum(-1)
    if distance == "euclidean":
        return (a - b).norm(dim=-1)
    if distance == "cosine":
        return 1.0 - F.cosine_similarity(a, b, dim=-1)
    raise ValueError(f"distance must be 'squared_euclidean', 'euclidean' or 'cosine', got {distance!r}.")


class TripletLoss(EmbeddingLoss):
    """``mean(max(0, d(z_an, z_ps) - d(z_an, z_ng) + margin))`` over ``[B, 3]`` triplets (Eq. 1).

    Eq. 1 sums over the batch; the mean keeps the learning rate independent of the batch
    size. ``distance``: ``"squared_euclidean"`` (Eq. 1, default), ``"euclidean"`` or
    ``"cosine"`` (``1 - cos``, the "other metrics" the paper mentions). A ``[B, S, 3]``
    batch counts as ``B * S`` triplets.

    Returns ``loss_triplet`` and the mean anchor-positive / anchor-negative distances and
    the share of triplets that still violate the margin.
    """

    def __init__(self, encoder, *, margin: float = 1.0, distance: Literal["squared_euclidean", "euclidean", "cosine"] = "squared_euclidean"):
        super().__init__(encoder)
        if margin < 0:
            raise ValueError(f"margin must be >= 0, got {margin}.")
        pair_distance(torch.zeros(1, 1), torch.zeros(1, 1), distance)  # validates the name
        self.margin = float(margin)
        self.distance = distance

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        z = self.embed(tensordict, 3)
        anchor, positive, negative = z.unbind(-2)
        d_pos = pair_distance(anchor, positive, self.distance)
        d_neg = pair_distance(anchor, negative, self.distance)
        hinge = (d_pos - d_neg + self.margin).clamp_min(0.0)
        return TensorDict(
            {
                "loss_triplet": hinge.mean(),
                "distance_positive": d_pos.mean().detach(),
                "distance_negative": d_neg.mean().detach(),
                "active_share": (hinge > 0).float().mean().detach(),
            },
            batch_size=[],
        )
