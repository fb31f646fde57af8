"""Reinforcement learning on top of a frozen encoder."""

from .ppo import PPOConfig, train_ppo

__all__ = ["PPOConfig", "train_ppo"]
