"""The pretraining configuration: a YAML file plus ``key=value`` overrides, every field explicit."""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field
from typing import Any

from ..config import YamlConfig
from ..config_checks import (
    MAX_COUNT,
    MAX_SEED,
    MAX_WIDTH,
    check_at_most,
    check_number,
    check_threads,
    near_misses,
)
from ..devices import check_amp, check_device
from ..runs import check_logger

__all__ = ["PROBE_DEFAULTS", "PretrainConfig"]

#: the online probe's settings: every N steps (0: off), the share of episodes held out,
#: valued frames embedded per task, the split's seed, a dataset of unseen tasks ("": none),
#: value-matched triplets of held-out episodes scored for the triplet accuracy (0: none)
PROBE_DEFAULTS: dict[str, Any] = {"every": 0, "held_out": 0.1, "frames_per_task": 1000, "seed": 0, "unseen": "", "triplets": 2048}
#: the most frames per task or triplets the probe embeds (each is a frame through the encoder)
MAX_PROBE = 10**7


@dataclass
class PretrainConfig(YamlConfig):
    """Everything a pretraining run depends on; saved beside its outputs.

    ``sampler`` and ``loss`` override the method's defaults (``vep_torchrl.pretrain.METHODS``);
    ``encoder`` names a registered encoder class and its arguments (``in_channels`` and
    ``image_size`` come from the dataset).

    Args:
        dataset, plugins, method, run_dir, steps, batch_size, seed, encoder, sampler, loss,
        optimizer, checkpoint_every, keep_checkpoints, log_every, logger, device, amp,
        prefetch, frame_stack, threads, on_collapse, collapse_spread, collapse_patience,
        probe, augment: the fields below, each documented where it is declared (``vep
        pretrain --help`` lists them with their defaults).

    ``validate`` (run by ``load`` and ``from_dict``) checks every value, and the
    ``sampler``, ``loss`` and ``encoder`` keys against the method's sampler and loss and
    the encoder class; :class:`Pretrainer` runs the config.

    Examples:
        >>> from vep_torchrl import PretrainConfig
        >>> config = PretrainConfig.load(None, ["dataset=data/toy", "method=vep_infonce", "steps=200",
        ...                                     "sampler.v_thresh=0.05", "optimizer.lr=3e-4"])
        >>> config.method, config.steps, config.sampler, config.triplet_v_thresh
        ('vep_infonce', 200, {'v_thresh': 0.05}, 0.05)
        >>> config.optimizer  # the override kept the default optimiser's other settings
        {'name': 'adam', 'lr': 0.0003, 'betas': [0.9, 0.999], 'weight_decay': 0.0}
        >>> config.probe_settings["every"]  # the online probe is off by default
        0
        >>> PretrainConfig.from_dict({"sampler": {"v_thresh": 1.5}})
        Traceback (most recent call last):
        ...
        ValueError: sampler.v_thresh must be in (0, 1) for method 'vep' (values lie in (0, 1]; ...
        >>> PretrainConfig.from_dict({"loss": {"margn": 1.0}})
        Traceback (most recent call last):
        ...
        ValueError: unknown setting loss.margn (did you mean loss.margin?): TripletLoss ...
    """

    #: an OfflineDataset folder (with Monte Carlo values for the value-matched methods)
    dataset: str = ""
    #: modules (or .py files) imported first, which register methods, samplers, losses, encoders, suites (docs/extending.md)
    plugins: list[str] = field(default_factory=list)
    #: the pretraining method: vep, vep_eq1, vep_infonce, vep_temporal, tcn, vip, som, vr (vep pretrain --list)
    method: str = "vep"
    #: the run folder: new or empty, or this run with --resume
    run_dir: str = "runs/pretrain"
    #: optimiser steps (4,000 of 64: the Atari study's budget, where the default vep reads value)
    steps: int = 4000
    #: samples (triplets, tuples or frames) per step; 64, not the authors' 32: in-batch mining
    #: forms its triplets among the batch's frames, and 64 learned faster per frame seen
    batch_size: int = 64
    #: seeds the weights, the sampler's generator (per rank) and torch's RNG
    seed: int = 0
    #: the encoder: a registered class and its arguments (in_channels, image_size come from the dataset)
    encoder: dict[str, Any] = field(default_factory=lambda: {"class": "ConvEncoder", "embed_dim": 64})
    #: overrides of the method's sampler settings (e.g. v_thresh)
    sampler: dict[str, Any] = field(default_factory=dict)
    #: overrides of the method's loss settings (e.g. margin, temperature)
    loss: dict[str, Any] = field(default_factory=dict)
    #: adam or adamw and its settings: Adam at lr 1e-3, the settings every method of the Atari
    #: study learned at (the authors' lr 1e-4, betas 0.5 learned almost nothing in 4,000 steps;
    #: they are the preset examples/configs/atari_paper.yaml)
    optimizer: dict[str, Any] = field(default_factory=lambda: {"name": "adam", "lr": 1e-3, "betas": [0.9, 0.999], "weight_decay": 0.0})
    #: steps between checkpoints
    checkpoint_every: int = 500
    #: complete checkpoints kept (the newest)
    keep_checkpoints: int = 2
    #: steps between logged losses and collapse figures
    log_every: int = 10
    #: csv, tensorboard, wandb, mlflow or none (docs/devices.md, Trackers)
    logger: str = "csv"
    #: auto (CUDA when present, else cpu), cpu, cuda, cuda:N or mps
    device: str = "auto"
    #: mixed precision: off, bf16 (bfloat16 autocast) or fp16 (float16 with a gradient scaler, CUDA only)
    amp: str | bool = "off"  # YAML reads a bare off as false: the same
    #: batches drawn ahead in a thread (0: none, which keeps resume bitwise)
    prefetch: int = 0
    #: frames stacked on channels per encoder input (ant maze: 3 steps, 27 channels)
    frame_stack: int = 1
    #: torch threads (null: torch's default)
    threads: int | None = None
    #: warn (once) or stop (checkpoint and end the run) when the embeddings collapse
    on_collapse: str = "warn"
    #: collapse when the spread ratio to step 0 stays below this
    collapse_spread: float = 0.2
    #: for this many logging steps in a row
    collapse_patience: int = 5
    #: the online value probe on held-out episodes; every: 0 turns it off
    probe: dict[str, Any] = field(default_factory=lambda: dict(PROBE_DEFAULTS))
    #: augmentation of every sampled image: {kind: none} or {kind: shift, pad: 4} (DrQ random shift)
    augment: dict[str, Any] = field(default_factory=lambda: {"kind": "none"})

    def validate(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every", "log_every", "keep_checkpoints", "frame_stack"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}.")
        for name, high in (("steps", MAX_COUNT), ("batch_size", 1 << 20), ("checkpoint_every", MAX_COUNT),
                           ("log_every", MAX_COUNT), ("keep_checkpoints", 1000), ("frame_stack", 64)):
            check_at_most(name, getattr(self, name), high)
        if self.batch_size < 2:
            raise ValueError(f"batch_size must be >= 2 (the collapse monitor measures the spread of a batch), got {self.batch_size}.")
        if not isinstance(self.prefetch, int) or self.prefetch < 0:
            raise ValueError(f"prefetch must be an integer >= 0, got {self.prefetch!r}.")
        check_at_most("prefetch", self.prefetch, 64, "batches held ahead in memory")
        check_number("seed", self.seed, low=0, high=MAX_SEED, integer=True)
        check_logger(self.logger)
        check_device(self.device)
        check_amp(self.amp)
        for name in ("encoder", "sampler", "loss", "optimizer", "probe", "augment"):
            if not isinstance(getattr(self, name), dict):
                raise ValueError(f"{name} must be a mapping, got {getattr(self, name)!r}.")
        if self.on_collapse not in ("warn", "stop"):
            raise ValueError(f"on_collapse must be 'warn' or 'stop', got {self.on_collapse!r}.")
        unknown = sorted(set(self.probe) - set(PROBE_DEFAULTS))
        if unknown:
            raise ValueError(f"unknown probe setting(s) {unknown}; known: {sorted(PROBE_DEFAULTS)}."
                             f"{near_misses(unknown, PROBE_DEFAULTS)}")
        every = self.probe_settings["every"]
        if not isinstance(every, int) or isinstance(every, bool) or every < 0:
            raise ValueError(f"probe.every must be an integer >= 0 (0: no online probe), got {every!r}.")
        check_at_most("probe.every", every, MAX_COUNT)
        if self.threads is not None and (not _is_int(self.threads) or self.threads < 1):
            raise ValueError(f"threads must be an integer >= 1, or null (torch's default), got {self.threads!r}.")
        check_threads("threads", self.threads)
        if not _is_number(self.collapse_spread) or not 0.0 < self.collapse_spread < 1.0:
            raise ValueError(f"collapse_spread must be in (0, 1) (a ratio to the starting spread), got {self.collapse_spread!r}.")
        if not _is_int(self.collapse_patience) or self.collapse_patience < 1:
            raise ValueError(f"collapse_patience must be an integer >= 1, got {self.collapse_patience!r}.")
        check_at_most("collapse_patience", self.collapse_patience, MAX_COUNT)
        self._validate_probe()
        self._validate_optimizer()
        from ..transforms.augment import make_augmentation

        make_augmentation(self.augment, seed=0)  # a bad spec fails with its message before the run starts
        embed_dim = self.encoder.get("embed_dim")
        if embed_dim is not None and (not _is_int(embed_dim) or embed_dim < 1):
            raise ValueError(f"encoder.embed_dim must be an integer >= 1, got {embed_dim!r}.")
        check_at_most("encoder.embed_dim", embed_dim, MAX_WIDTH)
        self._validate_v_thresh()
        self._validate_keywords()

    def _validate_keywords(self) -> None:
        """The ``sampler``, ``loss`` and ``encoder`` sections' keys against the keyword
        arguments of the method's sampler and loss and of the encoder class (a method
        registered after the config is read is checked when the run builds it)."""
        from ..config_checks import check_keywords, check_like_defaults
        from ..models.encoders import ENCODERS
        from .methods import METHODS

        method = METHODS.get(self.method)
        if method is not None:
            for section, target in (("sampler", method.sampler), ("loss", method.loss)):
                name = getattr(target, "__name__", repr(target))
                check_keywords(section, getattr(self, section), target, what=f"{name} (method {self.method!r})",
                               skip=("encoder",))
                check_like_defaults(section, getattr(self, section), target)  # loss.margin=nan: a string, not a number
        cls = ENCODERS.get(self.encoder.get("class"))
        if cls is not None:
            check_keywords("encoder", [k for k in self.encoder if k != "class"], cls, what=cls.__name__)
            check_like_defaults("encoder", {k: v for k, v in self.encoder.items() if k != "class"}, cls)

    def _validate_probe(self) -> None:
        probe = self.probe_settings
        if not probe["every"]:
            return  # the probe is off: its other settings are unused
        held_out, frames, seed, unseen = probe["held_out"], probe["frames_per_task"], probe["seed"], probe["unseen"]
        if not _is_number(held_out) or not 0.0 < held_out < 1.0:
            raise ValueError(f"probe.held_out is the share of episodes held out, in (0, 1); got {held_out!r}.")
        if not _is_int(frames) or frames < 10:
            raise ValueError(f"probe.frames_per_task must be an integer >= 10, got {frames!r}.")
        check_at_most("probe.frames_per_task", frames, MAX_PROBE)
        check_number("probe.seed", seed, low=0, high=MAX_SEED, integer=True)
        if not isinstance(unseen, str):
            raise ValueError(f"probe.unseen is a dataset folder of unseen tasks ('': none), got {unseen!r}.")
        if not _is_int(probe["triplets"]) or probe["triplets"] < 0:
            raise ValueError(f"probe.triplets is how many held-out triplets to score (0: none), got {probe['triplets']!r}.")
        check_at_most("probe.triplets", probe["triplets"], MAX_PROBE)

    def _validate_optimizer(self) -> None:
        import inspect

        import torch

        spec = self.optimizer
        classes = {"adam": torch.optim.Adam, "adamw": torch.optim.AdamW}
        name = spec.get("name", "adam")
        if not isinstance(name, str) or name.lower() not in classes:
            raise ValueError(f"optimizer.name must be one of {sorted(classes)}, got {name!r}.")
        known = set(inspect.signature(classes[name.lower()]).parameters) - {"self", "params"}
        unknown = sorted(set(spec) - known - {"name"}, key=str)
        if unknown:
            raise ValueError(f"unknown optimizer setting(s) {unknown} for {name}; known: {sorted(known | {'name'})}."
                             f"{near_misses(unknown, known)}")
        lr = spec.get("lr", 1e-3)
        if not _is_number(lr) or not 0.0 < lr < math.inf:
            raise ValueError(f"optimizer.lr must be a finite number > 0, got {lr!r}.")
        if "betas" in spec:
            betas = spec["betas"]
            if (not isinstance(betas, (list, tuple)) or len(betas) != 2
                    or not all(_is_number(b) and 0.0 <= b < 1.0 for b in betas)):
                raise ValueError(f"optimizer.betas must be two numbers in [0, 1), e.g. [0.5, 0.999], got {betas!r}.")
        for key in ("weight_decay", "eps"):
            value = spec.get(key, 0.0)
            if not _is_number(value) or not 0.0 <= value < math.inf:
                raise ValueError(f"optimizer.{key} must be a finite number >= 0, got {value!r}.")

    def _validate_v_thresh(self) -> None:
        """``sampler.v_thresh`` against the method's sampler (a method registered after the
        config is read is checked by its sampler when the run builds it)."""
        from ..samplers import TemporalValueSampler, ValueTripletSampler
        from .methods import METHODS

        method = METHODS.get(self.method)
        if method is None:
            return
        settings = {**method.sampler_kwargs, **self.sampler}
        if "v_thresh" not in settings:
            return
        v = settings["v_thresh"]
        sampler = method.sampler if isinstance(method.sampler, type) else None
        if sampler is not None and issubclass(sampler, ValueTripletSampler) and not (_is_number(v) and 0.0 < v < 1.0):
            raise ValueError(
                f"sampler.v_thresh must be in (0, 1) for method {self.method!r} (values lie in (0, 1]; "
                f"the paper uses 0.03 to 0.15), got {v!r}."
            )
        if (sampler is not None and issubclass(sampler, TemporalValueSampler) and v is not None
                and not (_is_number(v) and 0.0 < v < math.inf)):
            raise ValueError(f"sampler.v_thresh must be a number > 0, or null (unbounded), for method {self.method!r}, got {v!r}.")

    @property
    def triplet_v_thresh(self) -> float:
        """The value window of the probe's held-out triplets: the method's ``v_thresh``
        where its sampler has one in (0, 1), else 0.1 (the authors' runs)."""
        from .methods import METHODS

        method = METHODS.get(self.method)
        v = {**(method.sampler_kwargs if method else {}), **self.sampler}.get("v_thresh")
        return float(v) if _is_number(v) and 0.0 < v < 1.0 else 0.1

    @property
    def probe_settings(self) -> dict[str, Any]:
        """``probe`` over :data:`PROBE_DEFAULTS`."""
        return {**PROBE_DEFAULTS, **self.probe}


def _is_int(value: Any) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)
