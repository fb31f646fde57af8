"""TorchRL transforms for env pipelines and replay buffers: frozen encoders, and torch-only
grayscale and resize of frames, and both fitted to an encoder's input (docs/composing.md)."""

from .fit_frames import FitFrames
from .frames import LUMA_WEIGHTS, GrayFrames, ResizeFrames
from .frozen_encoder import FrozenEncoder, encoder_transforms

__all__ = ["LUMA_WEIGHTS", "FitFrames", "FrozenEncoder", "GrayFrames", "ResizeFrames", "encoder_transforms"]
