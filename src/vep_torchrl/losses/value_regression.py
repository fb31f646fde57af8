"""The value-regression baseline (paper Sec. VI): encoder + linear head regressing ``mc_value``."""

from __future__ import annotations

from dataclasses import dataclass

import torch.nn.functional as F
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from ..data.schema import PIXELS, VALUE
from .base import EmbeddingLoss

__all__ = ["ValueRegressionLoss"]


class ValueRegressionLoss(EmbeddingLoss):
    """MSE between ``head(encoder(frame))`` and the frame's Monte Carlo value.

    The linear ``head`` is part of the loss module, so only the encoder is exported after
    pretraining (the head is dropped, as in the paper). Takes any batch shape of frames.

    Args:
        encoder: the :class:`~vep_torchrl.models.ImageEncoder` to pretrain; its
            ``embed_dim`` sizes the head.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import ConvEncoder, ValueRegressionLoss
        >>> _ = torch.manual_seed(0)
        >>> loss = ValueRegressionLoss(ConvEncoder(image_size=36, embed_dim=8))
        >>> loss.head
        Linear(in_features=8, out_features=1, bias=True)
        >>> g = torch.Generator().manual_seed(0)
        >>> pixels = torch.randint(0, 256, (4, 3, 1, 36, 36), dtype=torch.uint8, generator=g)
        >>> batch = TensorDict({"pixels": pixels, "mc_value": torch.rand(4, 3, generator=g)}, [4, 3])
        >>> out = loss(batch)
        >>> prediction = loss.head(loss.encoder(batch["pixels"])).squeeze(-1)
        >>> mse = (prediction - batch["mc_value"]).pow(2).mean()
        >>> prediction.shape, bool(torch.isclose(out["loss_value"], mse))
        (torch.Size([4, 3]), True)
    """

    @dataclass
    class _AcceptedKeys:
        pixels: NestedKey = PIXELS
        value: NestedKey = VALUE

    def __init__(self, encoder):
        super().__init__(encoder)
        self.head = nn.Linear(encoder.embed_dim, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        keys = tensordict.keys(include_nested=True)
        if self.tensor_keys.value not in keys:
            raise KeyError(
                f"ValueRegressionLoss needs {self.tensor_keys.value!r} in the batch: add values to the "
                "dataset first (OfflineDataset.add_values(gamma=...) or `vep values`)."
            )
        prediction = self.head(self.encoder(tensordict.get(self.tensor_keys.pixels))).squeeze(-1)
        target = tensordict.get(self.tensor_keys.value).reshape(prediction.shape).float()
        return TensorDict({"loss_value": F.mse_loss(prediction, target)}, batch_size=[])
