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
