"""TorchRL replay-buffer samplers: the VEP value-triplet sampler and the baselines' samplers."""

from .base import IndexedSampler
from .value_triplet import ValueTripletSampler

__all__ = ["IndexedSampler", "ValueTripletSampler"]
