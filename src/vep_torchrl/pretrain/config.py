"""The pretraining configuration: a YAML file plus ``key=value`` overrides, every field explicit."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import YamlConfig
from ..runs import check_logger

__all__ = ["PretrainConfig"]


@dataclass
class PretrainConfig(YamlConfig):
    """Everything a pretraining run depends on; saved beside its outputs.

    ``sampler`` and ``loss`` override the method's defaults (``vep_torchrl.pretrain.METHODS``);
    ``encoder`` names a registered encoder class and its arguments (``in_channels`` and
    ``image_size`` come from the dataset).
    """

    dataset: str = ""
    method: str = "vep"
    run_dir: str = "runs/pretrain"
    steps: int = 1000
    batch_size: int = 32
    seed: int = 0
    encoder: dict[str, Any] = field(default_factory=lambda: {"class": "ConvEncoder", "embed_dim": 64})
    sampler: dict[str, Any] = field(default_factory=dict)
    loss: dict[str, Any] = field(default_factory=dict)
    # the authors' optimiser (REFERENCE.md section 1)
    optimizer: dict[str, Any] = field(default_factory=lambda: {"name": "adam", "lr": 1e-4, "betas": [0.5, 0.999], "weight_decay": 0.0})
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    log_every: int = 10
    logger: str = "csv"
    prefetch: int = 0
    # frames stacked on channels per encoder input (ant maze: 3 steps, 27 channels)
    frame_stack: int = 1
    threads: int | None = None

    def validate(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "keep_checkpoints", "frame_stack"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if not isinstance(self.prefetch, int) or self.prefetch < 0:
            raise ValueError(f"prefetch must be an integer >= 0, got {self.prefetch!r}.")
        check_logger(self.logger)
        for name in ("encoder", "sampler", "loss", "optimizer"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a mapping, got {getattr(self, name)!r}.")
