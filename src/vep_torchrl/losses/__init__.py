"""Pretraining losses as TorchRL ``LossModule`` s returning ``loss_*`` entries."""

from .base import EmbeddingLoss
from .contrastive import ContrastiveLoss
from .infonce import InfoNCELoss
from .triplet import TripletLoss
from .value_regression import ValueRegressionLoss
from .vip import VIPLoss

__all__ = ["ContrastiveLoss", "EmbeddingLoss", "InfoNCELoss", "TripletLoss", "VIPLoss", "ValueRegressionLoss"]
