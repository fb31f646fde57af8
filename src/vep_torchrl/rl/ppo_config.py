"""PPO's hyperparameters, checked by type and range when a run's config is read."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ..config import check_fields
from ..config_checks import MAX_SEED, MAX_WIDTH, check_at_most, check_number

__all__ = ["PPOConfig"]


@dataclass
class PPOConfig:
    """PPO hyperparameters: the authors' RLlib values (docs/reference.md, Downstream PPO: clip 0.1,
    entropy 0.01, value clip 10, lr 1e-4, 10 epochs, gamma 0.95), with the batch (20000 ->
    4096 frames), minibatch (2000 -> 512) and run length (25M -> 1M frames) scaled to a CPU.
    Frames are agent steps (each one ``frame_skip`` emulator frames).

    Args:
        num_envs: envs stepped side by side.
        frames_per_batch: agent steps per rollout batch (all envs together; a multiple of
            ``num_envs``), each batch one PPO update.
        total_frames: agent steps of the whole run.
        epochs: passes over each batch.
        minibatch: steps per minibatch.
        sequence_length: 0: minibatches of shuffled single steps; ``L > 0``: of shuffled
            ``L``-step sequences of one env (an end-to-end encoder then embeds each frame
            once).
        embedding_norm: agent steps of random actions whose statistics standardise a frozen
            encoder's embedding stack (0: none).
        lr: Adam's learning rate.
        gamma, lmbda: GAE's discount and lambda.
        clip_epsilon: the clipped surrogate's epsilon.
        entropy_coeff, critic_coeff: the entropy bonus and value loss weights.
        clip_value: the value clipping range (``None``: no clipping).
        max_grad_norm: the gradient norm clip.
        hidden: 0: one linear layer per head; ``> 0``: a 2-layer MLP of that width.
        num_frames: embeddings (or frames) stacked into the policy input.
        frame_stack: observations stacked on channels before the encoder.
        collector_workers: 0: collect in this process; ``k > 0``: ``k`` worker processes.
        extra_keys: observations the heads read next to the embedding stack.
        seed: seeds the weights and the envs.

    Examples:
        >>> from vep_torchrl import PPOConfig
        >>> config = PPOConfig(num_envs=2, frames_per_batch=32, total_frames=64, minibatch=16)
        >>> config.validate()
        >>> config.frames_per_batch // config.num_envs, config.lr, config.gamma, config.clip_epsilon
        (16, 0.0001, 0.95, 0.1)
        >>> PPOConfig(frames_per_batch=100).validate()
        Traceback (most recent call last):
        ...
        ValueError: ppo.frames_per_batch (100) must be a multiple of ppo.num_envs (8).
        >>> PPOConfig(gamma=1.5).validate()
        Traceback (most recent call last):
        ...
        ValueError: ppo.gamma must be in [0, 1], got 1.5.
    """

    num_envs: int = 8
    frames_per_batch: int = 4096
    total_frames: int = 1_000_000
    epochs: int = 10
    minibatch: int = 512
    # 0: minibatches of shuffled single steps; L > 0: of shuffled L-step sequences of one env
    # (minibatch / L of them), along which an end-to-end encoder embeds each frame once
    # instead of once per stacked position (FrameStackEncoder: ~num_frames x fewer passes)
    sequence_length: int = 0
    # > 0: agent steps of random actions whose per-dimension mean and standard deviation of
    # a frozen encoder's embedding stack standardise the heads' input (ObservationNorm); 0: none
    embedding_norm: int = 0
    lr: float = 1e-4
    gamma: float = 0.95
    lmbda: float = 0.95
    clip_epsilon: float = 0.1
    entropy_coeff: float = 0.01
    critic_coeff: float = 0.5
    clip_value: float | None = 10.0
    max_grad_norm: float = 0.5
    hidden: int = 0  # 0: one linear layer per head (Atari, navigation); > 0: a 2-layer MLP
    num_frames: int = 4  # embeddings (or frames) stacked into the policy input
    # observations stacked on channels *before* the encoder (ant maze: 3 steps of 9 channels,
    # the paper's 27-channel input); 1: the encoder embeds each frame alone
    frame_stack: int = 1
    collector_workers: int = 0  # 0: collect in this process; k > 0: MultiSyncCollector, k processes
    # observations the heads read next to the embedding stack (navigation: the odometry,
    # which the paper passes with the embeddings, Sec. IV-C)
    extra_keys: list[str] = field(default_factory=list)
    seed: int = 0

    def validate(self) -> None:
        """Raise ``ValueError`` naming the setting (``ppo.<name>``) on a value of the wrong
        type or out of range; runs when a :class:`TrainConfig` is validated."""
        check_fields(self, prefix="ppo.")  # types first: the range checks compare numbers
        for name in ("num_envs", "frames_per_batch", "total_frames", "epochs", "minibatch", "num_frames", "frame_stack"):
            if getattr(self, name) < 1:
                raise ValueError(f"ppo.{name} must be an integer >= 1, got {getattr(self, name)!r}.")
        if self.embedding_norm < 0:
            raise ValueError(f"ppo.embedding_norm must be an integer >= 0 (0: no standardisation), got {self.embedding_norm!r}.")
        if self.hidden < 0:
            raise ValueError(f"ppo.hidden must be an integer >= 0 (0: one linear layer per head), got {self.hidden!r}.")
        for name in ("gamma", "lmbda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ppo.{name} must be in [0, 1], got {getattr(self, name)!r}.")
        for name in ("lr", "clip_epsilon", "max_grad_norm"):
            if not 0.0 < getattr(self, name) < math.inf:
                raise ValueError(f"ppo.{name} must be a finite number > 0, got {getattr(self, name)!r}.")
        for name in ("entropy_coeff", "critic_coeff"):
            if not 0.0 <= getattr(self, name) < math.inf:
                raise ValueError(f"ppo.{name} must be a finite number >= 0, got {getattr(self, name)!r}.")
        if self.clip_value is not None and not 0.0 < self.clip_value < math.inf:
            raise ValueError(f"ppo.clip_value must be a finite number > 0, or null (no value clipping), got {self.clip_value!r}.")
        for name, high in (("num_envs", 4096), ("frames_per_batch", 10**8), ("total_frames", 10**12), ("epochs", 1000),
                           ("minibatch", 10**8), ("num_frames", 64), ("frame_stack", 64), ("hidden", MAX_WIDTH),
                           ("embedding_norm", 10**8), ("sequence_length", 10**8), ("collector_workers", 4096)):
            check_at_most(f"ppo.{name}", getattr(self, name), high)
        check_number("ppo.seed", self.seed, low=0, high=MAX_SEED, integer=True)
        if self.frames_per_batch % self.num_envs:
            raise ValueError(
                f"ppo.frames_per_batch ({self.frames_per_batch}) must be a multiple of ppo.num_envs ({self.num_envs})."
            )
        steps = self.frames_per_batch // self.num_envs
        if self.sequence_length < 0 or (self.sequence_length and (steps % self.sequence_length
                                                                  or self.minibatch % self.sequence_length)):
            raise ValueError(f"ppo.sequence_length must be 0 or divide both the steps per env of a batch "
                             f"(ppo.frames_per_batch / ppo.num_envs = {steps}) and ppo.minibatch ({self.minibatch}), "
                             f"got {self.sequence_length!r}.")
        workers = self.collector_workers
        if workers < 0 or (workers and self.num_envs % workers):
            raise ValueError(f"ppo.collector_workers must be 0 or divide ppo.num_envs ({self.num_envs}), got {workers!r}.")
