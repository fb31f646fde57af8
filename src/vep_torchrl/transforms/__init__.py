"""TorchRL transforms for env pipelines and replay buffers."""

from .frozen_encoder import FrozenEncoder, encoder_transforms

__all__ = ["FrozenEncoder", "encoder_transforms"]
