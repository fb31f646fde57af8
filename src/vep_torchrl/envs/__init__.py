"""Environments: one module per benchmark suite.

The names below are imported on first use (a module-level ``__getattr__``), so that
``import vep_torchrl.envs`` (and the gymnasium registration in :mod:`.registration`) loads
no env: the Atari suite needs ale-py, the ant maze MuJoCo and dm_control.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..lazy import lazy_attributes
from .registration import register_envs

if TYPE_CHECKING:
    from .ant_goto import AntGoToEnv
    from .ant_maze import AntMazeEnv, AntMazeGymEnv
    from .atari import SHOOTER_ACTIONS, SHOOTER_GAMES, AtariShooterEnv, ShooterGame, shooter_game
    from .atari_ale import AtariShooterPlayer, PlayerSnapshot
    from .street_nav import CITY_STYLES, StreetNavEnv, StreetNavGymEnv, make_city
    from .toy import ToyClimbEnv

# public name -> the submodule that defines it
_EXPORTS: dict[str, str] = {
    "AntGoToEnv": "ant_goto",
    "AntMazeEnv": "ant_maze",
    "AntMazeGymEnv": "ant_maze",
    "AtariShooterEnv": "atari",
    "AtariShooterPlayer": "atari_ale",
    "CITY_STYLES": "street_nav",
    "PlayerSnapshot": "atari_ale",
    "SHOOTER_ACTIONS": "atari",
    "SHOOTER_GAMES": "atari",
    "ShooterGame": "atari",
    "StreetNavEnv": "street_nav",
    "StreetNavGymEnv": "street_nav",
    "ToyClimbEnv": "toy",
    "make_city": "street_nav",
    "shooter_game": "atari",
}

__all__ = [
    "CITY_STYLES", "SHOOTER_ACTIONS", "SHOOTER_GAMES", "AntGoToEnv", "AntMazeEnv", "AntMazeGymEnv", "AtariShooterEnv",
    "AtariShooterPlayer", "PlayerSnapshot", "ShooterGame", "StreetNavEnv", "StreetNavGymEnv", "ToyClimbEnv", "make_city",
    "register_envs", "shooter_game",
]


__getattr__, __dir__ = lazy_attributes(__name__, globals(), _EXPORTS, __all__)
