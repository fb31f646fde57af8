"""TorchRL transforms for env pipelines and replay buffers: frozen encoders, and torch-only
grayscale and resize of frames (docs/composing.md)."""

from .frames import LUMA_WEIGHTS, GrayFrames, ResizeFrames
from .frozen_encoder import FrozenEncoder, encoder_transforms

__all__ = ["LUMA_WEIGHTS", "FrozenEncoder", "GrayFrames", "ResizeFrames", "encoder_transforms"]
