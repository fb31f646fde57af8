"""The city navigation suite: ``env=nav:<City>``, ``vep collect --benchmark nav``.

Six procedural cities in the StreetLearn data model, or a real StreetLearn LevelDB with
``env_kwargs.streetlearn`` (then any area name); docs/navigation.md. The heads read the
odometry next to the embeddings (paper Sec. IV-C); PPO collects in two processes (the
renderer is numpy). Demonstrations are the authors' routes (``{kind: route}``).
"""

from __future__ import annotations

import functools
from typing import Any

from ..collect import collect_street_nav
from ..envs import CITY_STYLES, StreetNavEnv
from ..envs.street_nav import canonical_city
from ..suite import Suite, register_suite

__all__ = ["NAV"]


def _make_env(task: str, env_kwargs: dict[str, Any], encoder) -> Any:
    if "streetlearn" not in env_kwargs:
        return functools.partial(StreetNavEnv, canonical_city(task), **env_kwargs)
    # read the LevelDB once, here: it admits one process, and collector workers get the
    # city and its memory-mapped panoramas by pickling
    from ..envs.street_nav.streetlearn import read_streetlearn

    rest = {k: v for k, v in env_kwargs.items() if k != "streetlearn"}
    displacement = {"displacement": rest["displacement"]} if "displacement" in rest else {}
    city, views = read_streetlearn(env_kwargs["streetlearn"], name=task, **displacement)
    return functools.partial(StreetNavEnv, city, views=views, **rest)


def _task_name(name: str) -> str:
    return canonical_city(name)


NAV = register_suite(Suite(
    name="nav",
    description="city navigation (procedural StreetLearn-model cities, or real StreetLearn data)",
    tasks=tuple(CITY_STYLES),
    task_name=_task_name,
    make_env=_make_env,
    env_classes=lambda: [StreetNavEnv],
    env_skip=frozenset({"city", "num_envs", "views", "share"}),
    ppo_defaults={"extra_keys": ["odometry"], "collector_workers": 2},
    collect=collect_street_nav,
    collect_defaults={"frames_per_task": 10_000, "policy": {"kind": "route"}},
    held_out_keys=("policy", "env_kwargs", "workers"),
    default_tasks=("WallStreet", "UnionSquare"),
))
