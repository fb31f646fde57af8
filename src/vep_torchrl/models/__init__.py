"""Encoders and their checkpoints."""

from .checkpoint import load_encoder, read_checkpoint_config, save_encoder
from .encoders import (
    ENCODERS,
    ConvEncoder,
    DMCVBEncoder,
    ImageEncoder,
    TEncoder,
    build_encoder,
    register_encoder,
)

__all__ = [
    "ENCODERS",
    "ConvEncoder",
    "DMCVBEncoder",
    "ImageEncoder",
    "TEncoder",
    "build_encoder",
    "load_encoder",
    "read_checkpoint_config",
    "register_encoder",
    "save_encoder",
]
