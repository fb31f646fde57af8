"""Environments: one module per benchmark suite."""

from .atari import SHOOTER_ACTIONS, SHOOTER_GAMES, AtariShooterEnv, ShooterGame, shooter_game
from .street_nav import CITY_STYLES, StreetNavEnv, StreetNavGymEnv, make_city
from .toy import ToyClimbEnv

__all__ = [
    "CITY_STYLES", "SHOOTER_ACTIONS", "SHOOTER_GAMES", "AtariShooterEnv", "ShooterGame", "StreetNavEnv", "StreetNavGymEnv",
    "ToyClimbEnv", "make_city", "shooter_game",
]
