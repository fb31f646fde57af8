"""gymnasium ids for the benchmark envs: one ``vep/<Family>-<name>-v0`` per maze, city, ..."""

from __future__ import annotations

from collections.abc import Iterable

import gymnasium as gym

__all__ = ["register_family"]


def register_family(env_class: type, family: str, names: Iterable[str], argument: str) -> list[str]:
    """Register ``vep/<family>-<name>-v0`` for each of ``names``, built as
    ``env_class(**{argument: name})``; returns the ids (ids already registered are kept)."""
    ids = []
    for name in names:
        env_id = f"vep/{family}-{name}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=f"{env_class.__module__}:{env_class.__qualname__}", kwargs={argument: name})
        ids.append(env_id)
    return ids
