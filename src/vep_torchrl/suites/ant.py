"""The ant-maze suites: ``env=ant:<maze>`` (pixels) and ``env=antgoto:<maze>`` (the ant's
state-based go-to-target task, ``encoder=none``); ``vep collect --benchmark ant``.

DMC-VB's seven mazes on dm_control (docs/ant_maze.md); MuJoCo loads only when a maze is
built. The paper's ant policy (Sec. V): a 2x256 MLP on a 64-d embedding of 3 stacked steps
of the 3 cameras (27 channels), 20 epochs per update, a 1200-step horizon (4 envs x 1200).
The waypoint follower learns on 16 envs x 256 steps per batch with 2x256 MLP heads on the
28-d observation. Demonstrations: the trot, the trained follower or random actions.
"""

from __future__ import annotations

import functools
from typing import Any

from ..collect import collect_ant_maze
from ..suite import Suite, register_suite

__all__ = ["ANT", "ANT_GOTO"]

def _mazes() -> list[str]:
    from ..envs.ant_maze import MAZES

    return list(MAZES)


def _maze_name(name: str) -> str:
    from ..envs.ant_maze import maze_name

    return maze_name(name)


def _maze_env(task: str, env_kwargs: dict[str, Any], encoder) -> Any:
    from ..envs.ant_maze import AntMazeEnv

    return functools.partial(AntMazeEnv, _maze_name(task), **env_kwargs)


def _goto_env(task: str, env_kwargs: dict[str, Any], encoder) -> Any:
    from ..envs.ant_goto import AntGoToEnv

    return functools.partial(AntGoToEnv, _maze_name(task), **env_kwargs)


def _maze_classes() -> list[type]:
    from ..envs.ant_maze import AntMaze, AntMazeEnv  # AntMazeEnv passes its keywords on to AntMaze

    return [AntMazeEnv, AntMaze]


def _goto_classes() -> list[type]:
    from ..envs.ant_goto import AntGoToEnv
    from ..envs.ant_maze import AntMaze

    return [AntGoToEnv, AntMaze]


def _states_only(task: str, encoder: str) -> None:
    if encoder != "none":
        raise ValueError(f"antgoto:{task} observes states, not pixels: train it with encoder=none.")


_SKIP = frozenset({"maze", "num_envs", "device"})

ANT = register_suite(Suite(
    name="ant",
    description="ant mazes (DMC-VB on dm_control), three cameras",
    tasks=_mazes,
    task_name=_maze_name,
    make_env=_maze_env,
    env_classes=_maze_classes,
    env_skip=_SKIP,
    ppo_defaults={"hidden": 256, "epochs": 20, "frame_stack": 3, "num_frames": 1, "num_envs": 4, "frames_per_batch": 4800,
                  "minibatch": 600, "gamma": 0.99, "collector_workers": 2},
    collect=collect_ant_maze,
    collect_defaults={"frames_per_task": 12_000, "policy": {"kind": "trot"}},
    held_out_keys=("policy", "env_kwargs", "workers"),
    default_tasks=("empty7x7", "medium7x7a"),
))

ANT_GOTO = register_suite(Suite(
    name="antgoto",
    description="the ant's state-based go-to-target task (train with encoder=none)",
    tasks=_mazes,
    task_name=_maze_name,
    make_env=_goto_env,
    env_classes=_goto_classes,
    env_skip=_SKIP | {"render", "start_goal", "goal_radius", "goal_jitter"},  # a state task with its own targets
    ppo_defaults={"extra_keys": ["observation"], "hidden": 256, "num_envs": 16, "frames_per_batch": 4096, "minibatch": 1024,
                  "epochs": 10, "lr": 3e-4, "gamma": 0.99, "clip_epsilon": 0.2, "entropy_coeff": 0.0, "clip_value": None,
                  "total_frames": 851_968, "collector_workers": 2},  # 208 batches
    check_train=_states_only,
))
