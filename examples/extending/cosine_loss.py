"""A plugin with an objective of its own: a cosine-margin triplet loss (docs/extending.md).

The paper's Eq. 1 pulls the anchor's embedding towards the positive's and pushes it from
the negative's in Euclidean distance. This objective does the same in angle:
``max(0, margin - cos(a, p) + cos(a, n))``, on VEP's value-matched triplets.

    vep pretrain --plugin examples/extending/cosine_loss.py method=vep_cosine \\
        dataset=runs/toy run_dir=runs/vep_cosine loss.margin=0.3
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict

from vep_torchrl.losses import EmbeddingLoss
from vep_torchrl.pretrain import Method, register_method
from vep_torchrl.samplers import ValueTripletSampler


class CosineMarginLoss(EmbeddingLoss):
    """``max(0, margin - cos(a, p) + cos(a, n))`` over ``[B, 3]`` triplets.

    Args:
        encoder: the encoder being pretrained.
        margin: how much closer in cosine the positive must be than the negative.
    """

    def __init__(self, encoder, margin: float = 0.2):
        super().__init__(encoder)
        if not 0.0 < float(margin) <= 2.0:
            raise ValueError(f"loss.margin is a cosine gap in (0, 2], got {margin!r}.")
        self.margin = float(margin)

    def forward(self, tensordict):
        z = self.embed(tensordict, 3)  # [B, 3, D]: checks the batch holds triplets, one encoder call
        pos = F.cosine_similarity(z[:, 0], z[:, 1], dim=-1)
        neg = F.cosine_similarity(z[:, 0], z[:, 2], dim=-1)
        # loss_* entries sum to the objective; the rest are logged diagnostics (detached)
        return TensorDict({
            "loss_cosine": torch.relu(self.margin - pos + neg).mean(),
            "cos_gap": (pos - neg).mean().detach(),
        }, [])


register_method(Method(
    "vep_cosine", ValueTripletSampler, CosineMarginLoss, {"v_thresh": 0.1}, {"margin": 0.2}, needs_values=True,
    description="value-matched triplets + a cosine-margin loss (examples/extending/cosine_loss.py)",
), replace=True)
