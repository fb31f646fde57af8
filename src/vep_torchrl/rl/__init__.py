"""Reinforcement learning on top of a frozen encoder."""

from .ppo import PPOConfig, train_ppo
from .train import TrainConfig, evaluate, run_training

__all__ = ["PPOConfig", "TrainConfig", "evaluate", "run_training", "train_ppo"]
