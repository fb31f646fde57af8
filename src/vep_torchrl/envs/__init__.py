"""Environments: one module per benchmark suite."""

from .atari import SHOOTER_ACTIONS, SHOOTER_GAMES, AtariShooterEnv, ShooterGame, shooter_game
from .toy import ToyClimbEnv

__all__ = ["SHOOTER_ACTIONS", "SHOOTER_GAMES", "AtariShooterEnv", "ShooterGame", "ToyClimbEnv", "shooter_game"]
