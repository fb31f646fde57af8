"""The VEP authors' margin pair loss (pytorch-metric-learning ``ContrastiveLoss()``; docs/reference.md, The authors' code)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey

from ..config_checks import check_number
from ..data.schema import PIXELS, VALUE
from .base import EmbeddingLoss, in_open_unit

__all__ = ["ContrastiveLoss"]


class ContrastiveLoss(EmbeddingLoss):
    """Margin loss over all pairs of a batch of L2-normalised embeddings.

    As the authors ran it (``pos_margin=0``, ``neg_margin=1``, Euclidean distance, hinges
    not squared): the anchors and positives of one sample share a label, each negative has
    a label of its own. Positive pairs contribute ``max(0, d - pos_margin)``, negative pairs
    ``max(0, neg_margin - d)``; each kind is averaged over its non-zero terms, and the two
    averages are added. Takes ``[B, 3]`` triplets or the temporal sampler's ``[B, S, 3]``.

    ``match="value"`` labels pairs by Monte Carlo value instead, the in-batch mining of
    :class:`~vep_torchrl.losses.TripletLoss` for the pair loss: two frames of the batch are a
    positive pair when their values (``"mc_value"``) lie within ``v_thresh``, a negative pair
    otherwise, whichever tuple they were drawn in.

    Args:
        encoder: the :class:`~vep_torchrl.models.ImageEncoder` (any module mapping frames
            to embeddings); embeddings are L2-normalised before distances.
        pos_margin, neg_margin: the hinges' margins.
        match: ``"sample"`` (the authors' labels, default) or ``"value"``.
        v_thresh: with ``match="value"``, the largest value distance of a positive pair, in (0, 1).

    Examples:
        One triplet of unit embeddings (an identity "encoder" takes them as its frames):
        ``d(a, p) = sqrt(2)`` is the positive pair's hinge and the negative pairs give
        ``1 - d(a, n)`` and ``1 - d(p, n)``, both above 0.

        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import ContrastiveLoss
        >>> loss = ContrastiveLoss(torch.nn.Identity())
        >>> batch = TensorDict({"pixels": torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.8, 0.6]]])}, [1, 3])
        >>> out = loss(batch)
        >>> round(out["loss_positive_pairs"].item(), 3), round(2**0.5, 3)
        (1.414, 1.414)
        >>> round(out["loss_negative_pairs"].item(), 3), round((1 - 0.4**0.5 + 1 - 0.8**0.5) / 2, 3)
        (0.237, 0.237)

        By value, the anchor (0.5) and the third frame (0.52) are the positive pair instead;
        of the negative pairs only ``(p, n)`` is closer than the margin:

        >>> batch["mc_value"] = torch.tensor([[0.5, 0.9, 0.52]])
        >>> out = ContrastiveLoss(torch.nn.Identity(), match="value", v_thresh=0.1)(batch)
        >>> round(out["loss_positive_pairs"].item(), 3), round(0.4**0.5, 3)
        (0.632, 0.632)
        >>> round(out["loss_negative_pairs"].item(), 3), round(1 - 0.8**0.5, 3)
        (0.106, 0.106)
    """

    @dataclass
    class _AcceptedKeys:
        pixels: NestedKey = PIXELS
        value: NestedKey = VALUE

    def __init__(self, encoder, *, pos_margin: float = 0.0, neg_margin: float = 1.0,
                 match: Literal["sample", "value"] = "sample", v_thresh: float = 0.1):
        super().__init__(encoder)
        if match not in ("sample", "value"):
            raise ValueError(f"match must be 'sample' (the authors' labels) or 'value' (pairs by value), got {match!r}.")
        if match == "value" and not in_open_unit(v_thresh):
            raise ValueError(f"match='value' needs v_thresh in (0, 1) (loss.v_thresh=0.1 in a config), got {v_thresh!r}.")
        check_number("pos_margin", pos_margin, low=0)
        check_number("neg_margin", neg_margin, low=0)
        self.pos_margin = float(pos_margin)
        self.neg_margin = float(neg_margin)
        self.match = match
        self.v_thresh = v_thresh

    @staticmethod
    def _mean_nonzero(terms: torch.Tensor) -> torch.Tensor:
        count = (terms > 0).sum()
        return terms.sum() / count.clamp_min(1)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        z = F.normalize(self.embed(tensordict, 3), dim=-1)
        embeddings = z.reshape(-1, z.shape[-1])
        if self.match == "value":
            key = self.tensor_keys.value
            if key not in tensordict.keys(include_nested=True):
                raise ValueError(f"ContrastiveLoss(match='value') pairs the batch's frames by their Monte Carlo values and the "
                                 f"batch has no {key!r}: add values (`vep values DATA --gamma 0.95 --reset-on-reward`) "
                                 "or train with match='sample' (loss.match=sample).")
            values = tensordict.get(key).reshape(-1)
            same = (values[:, None] - values[None, :]).abs() <= self.v_thresh
        else:
            b = z.shape[0]
            s = z[0].numel() // (3 * z.shape[-1])
            # anchors and positives of one sample share a label, every negative has its own
            labels = torch.arange(b * s * 3, device=z.device).reshape(b, s, 3)
            labels[..., :2] = torch.arange(b, device=z.device)[:, None, None] - b
            labels = labels.reshape(-1)
            same = labels[:, None] == labels[None, :]
        dist = torch.cdist(embeddings, embeddings)
        off_diagonal = ~torch.eye(len(embeddings), dtype=torch.bool, device=z.device)
        pos = (dist - self.pos_margin).clamp_min(0)[same & off_diagonal]
        neg = (self.neg_margin - dist).clamp_min(0)[~same]
        loss_pos, loss_neg = self._mean_nonzero(pos), self._mean_nonzero(neg)
        return TensorDict(
            {"loss_positive_pairs": loss_pos, "loss_negative_pairs": loss_neg}, batch_size=[]
        )
