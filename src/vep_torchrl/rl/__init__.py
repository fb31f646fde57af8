"""Reinforcement learning on top of a pretrained encoder: PPO and ``vep train``."""

from .ppo import PPO, FrameStackEncoder, PPOConfig, make_pipeline, serial_envs, train_ppo
from .train import TrainConfig, load_trained, run_training

__all__ = ["PPO", "FrameStackEncoder", "PPOConfig", "TrainConfig", "load_trained", "make_pipeline", "run_training", "serial_envs", "train_ppo"]
