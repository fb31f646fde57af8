"""The pretraining configuration: a YAML file plus ``key=value`` overrides, every field explicit."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from ..config import YamlConfig
from ..runs import check_logger

__all__ = ["PROBE_DEFAULTS", "PretrainConfig"]

#: the online probe's settings: every N steps (0: off), the share of episodes held out,
#: valued frames embedded per task, the split's seed, a dataset of unseen tasks ("": none)
PROBE_DEFAULTS: dict[str, Any] = {"every": 0, "held_out": 0.1, "frames_per_task": 1000, "seed": 0, "unseen": ""}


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
    # collapse detection (CollapseMonitor): the spread ratio to step 0 and its patience
    on_collapse: str = "warn"
    collapse_spread: float = 0.2
    collapse_patience: int = 5
    # online value probe (OnlineProbe); every=0 turns it off
    probe: dict[str, Any] = field(default_factory=lambda: dict(PROBE_DEFAULTS))

    def validate(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "keep_checkpoints", "frame_stack"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 (the collapse monitor measures the spread of a batch), got {self.batch_size}.")
        if not isinstance(self.prefetch, int) or self.prefetch < 0:
            raise ValueError(f"prefetch must be an integer >= 0, got {self.prefetch!r}.")
        check_logger(self.logger)
        for name in ("encoder", "sampler", "loss", "optimizer", "probe"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a mapping, got {getattr(self, name)!r}.")
        if self.on_collapse not in ("warn", "stop"):
            raise ValueError(f"on_collapse must be 'warn' or 'stop', got {self.on_collapse!r}.")
        unknown = sorted(set(self.probe) - set(PROBE_DEFAULTS))
        if unknown:
            raise ValueError(f"unknown probe setting(s) {unknown}; known: {sorted(PROBE_DEFAULTS)}.")
        every = self.probe_settings["every"]
        if not isinstance(every, int) or isinstance(every, bool) or every < 0:
            raise ValueError(f"probe.every must be an integer >= 0 (0: no online probe), got {every!r}.")

    @property
    def probe_settings(self) -> dict[str, Any]:
        """``probe`` over :data:`PROBE_DEFAULTS`."""
        return {**PROBE_DEFAULTS, **self.probe}
