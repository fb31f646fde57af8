"""gymnasium ids for the benchmark envs: one ``vep/<Family>-<name>-v0`` per maze, city, ...

``import vep_torchrl`` calls :func:`register_envs`, which registers every id with a lazy
string entry point (``"vep_torchrl.envs.ant_maze:AntMazeGymEnv"``): registering imports
nothing but gymnasium, and ``gymnasium.make("vep/AntMaze-medium7x7a-v0")`` imports the ant
maze (MuJoCo, dm_control) only then. The task names are listed here, not read from the env
modules, for that reason; ``tests/test_registration.py`` checks they match the modules'.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import NamedTuple

import gymnasium as gym

__all__ = ["GYM_FAMILIES", "GymFamily", "gym_ids", "register_envs", "register_family"]


class GymFamily(NamedTuple):
    """A family of gymnasium envs: ``vep/<family>-<name>-v0`` is ``entry_point(**{argument: name})``."""

    entry_point: str
    argument: str
    names: tuple[str, ...]


#: the registered families, by family name
GYM_FAMILIES: dict[str, GymFamily] = {
    # vep_torchrl.envs.ant_maze.MAZES
    "AntMaze": GymFamily(
        "vep_torchrl.envs.ant_maze:AntMazeGymEnv",
        "maze",
        ("empty7x7", "easy7x7a", "easy7x7b", "easy7x7c", "medium7x7a", "medium7x7b", "medium7x7c"),
    ),
    # vep_torchrl.envs.street_nav.CITY_STYLES
    "StreetNav": GymFamily(
        "vep_torchrl.envs.street_nav:StreetNavGymEnv",
        "city",
        ("WallStreet", "UnionSquare", "HudsonRiver", "CMU", "Allegheny", "SouthShore"),
    ),
}


def register_family(env_class: type | str, family: str, names: Iterable[str], argument: str) -> list[str]:
    """Register ``vep/<family>-<name>-v0`` for each of ``names``, built as
    ``env_class(**{argument: name})``; returns the ids (ids already registered are kept).

    ``env_class`` is a class or a ``"module:Class"`` entry point (imported by
    ``gymnasium.make``, not here)."""
    entry_point = env_class if isinstance(env_class, str) else f"{env_class.__module__}:{env_class.__qualname__}"
    ids = []
    for name in names:
        env_id = f"vep/{family}-{name}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=entry_point, kwargs={argument: name})
        ids.append(env_id)
    return ids


def register_envs() -> list[str]:
    """Register every family of :data:`GYM_FAMILIES` (lazily: nothing is imported); returns the ids.

    ``import vep_torchrl`` has already called it; calling it again registers nothing new
    (ids already registered are kept) and returns the same ids.

    Returns:
        The gymnasium ids ``vep/<Family>-<name>-v0``, family by family, in
        :data:`GYM_FAMILIES`' order.

    Examples:
        >>> import gymnasium as gym
        >>> from vep_torchrl.envs import register_envs
        >>> ids = register_envs()
        >>> len(ids), ids[0], ids[-1]
        (13, 'vep/AntMaze-empty7x7-v0', 'vep/StreetNav-SouthShore-v0')
        >>> register_envs() == ids, "vep/StreetNav-CMU-v0" in gym.registry
        (True, True)
        >>> gym.spec("vep/StreetNav-CMU-v0").kwargs
        {'city': 'CMU'}
    """
    return [env_id for family, spec in GYM_FAMILIES.items()
            for env_id in register_family(spec.entry_point, family, spec.names, spec.argument)]


def gym_ids(family: str | None = None) -> list[str]:
    """The ids of ``family`` (default: of every family), whether or not registered yet."""
    families = GYM_FAMILIES if family is None else {family: GYM_FAMILIES[family]}
    return [f"vep/{name}-{task}-v0" for name, spec in families.items() for task in spec.names]
