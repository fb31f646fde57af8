"""The Atari shooter suite: ``env=atari:<Game>``, ``vep collect --benchmark atari``.

Nine shooters with the six shared actions (docs/training.md). PPO collects with two worker
processes, which overlap env stepping with the encoder (benchmarks/bench_ppo.py: ~1.3x the
in-process Collector on 2 cores); rewards are clipped for learning, returns reported
unclipped. Demonstrations come from the behaviour policies of
:mod:`vep_torchrl.collect.policies` (uniform or sticky random play, trained agents, a
look-ahead planner, mixtures), played on ``AtariShooterPlayer`` (the same frames, plus the
RAM stored as ``"state"`` and the snapshots a planner needs).
"""

from __future__ import annotations

import functools
from typing import Any

from ..collect import collect_atari
from ..envs import SHOOTER_GAMES, AtariShooterEnv, shooter_game
from ..suite import Suite, register_suite

__all__ = ["ATARI"]


def _make_env(task: str, env_kwargs: dict[str, Any], encoder) -> Any:
    return functools.partial(AtariShooterEnv, shooter_game(task).name, **env_kwargs)


ATARI = register_suite(Suite(
    name="atari",
    description="Atari shooters (ale-py), the six shared actions",
    tasks=SHOOTER_GAMES,
    task_name=lambda name: shooter_game(name).name,
    make_env=_make_env,
    env_classes=lambda: [AtariShooterEnv],
    env_skip=frozenset({"game", "num_envs"}),
    env_defaults={"reward_clipping": True},
    ppo_defaults={"collector_workers": 2},
    collect=collect_atari,
    collect_defaults={"frames_per_task": 10_000, "policy": {"kind": "random"}, "num_envs": 8},
    held_out_keys=("policy", "num_envs", "sticky_actions"),
    default_tasks=("SpaceInvaders", "DemonAttack"),
    reference_score=lambda task: shooter_game(task).reference_score,
))
