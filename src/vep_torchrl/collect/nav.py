"""Collecting city navigation: route demonstrations (or random walks) in each city."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from ..data.schema import STATE
from ..data.writer import OfflineDatasetWriter
from .common import collect_tasks

__all__ = ["NAV_POLICIES", "collect_street_nav", "nav_episodes"]


#: navigation behaviour policies (see :func:`collect_street_nav`)
NAV_POLICIES = ("route", "random")


def nav_episodes(nav, policy: dict[str, Any], rng: np.random.Generator) -> Iterator[tuple[list[np.ndarray], list[float], bool, list[np.ndarray]]]:
    """Episodes of a :class:`StreetNav` under a navigation policy spec, forever:
    ``(views, rewards, reached the goal, poses)``, the pose (:meth:`StreetNav.state`) taken
    with each view.

    Args:
        nav: the navigation MDP (e.g. from :func:`~vep_torchrl.envs.street_nav.build_street_nav`).
        policy: ``{"kind": "route", ...}`` (see :func:`collect_street_nav`) or ``{"kind": "random"}``.
        rng: the numpy generator of the starts, routes and actions.

    Returns:
        an endless generator of episodes: lists of uint8 ``[3, 84, 84]`` views, of float
        rewards and of float32 ``[8]`` poses, and whether the goal was reached.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.collect import nav_episodes
        >>> from vep_torchrl.envs.street_nav import build_street_nav
        >>> nav = build_street_nav("CMU", max_steps=10)
        >>> views, rewards, reached, poses = next(nav_episodes(nav, {"kind": "random"},
        ...                                                    np.random.default_rng(0)))
        >>> len(views), views[0].shape, views[0].dtype, poses[0].shape, reached  # truncated
        (10, (3, 84, 84), dtype('uint8'), (8,), False)
        >>> route = {"kind": "route", "length": [1, 200]}
        >>> views, rewards, reached, poses = next(nav_episodes(build_street_nav("CMU"), route,
        ...                                                    np.random.default_rng(0)))
        >>> len(views), sum(rewards), reached  # a demonstration collects every milestone
        (193, 15.0, True)
    """
    from ..envs.street_nav.demonstrator import RouteDemonstrator

    spec = dict(policy)
    kind = spec.pop("kind", None)
    if kind == "route":
        yield from RouteDemonstrator(nav, **spec).episodes(rng)
    elif kind == "random" and not spec:
        while True:
            nav.reset(rng)
            views, rewards, states, terminated, truncated = [], [], [], False, False
            while not (terminated or truncated):
                views.append(nav.pixels())
                states.append(nav.state())
                r, terminated, truncated = nav.step(int(rng.integers(5)))
                rewards.append(r)
            yield views, rewards, terminated, states
    else:
        raise ValueError(
            f"bad navigation policy {policy!r}: use {{kind: route}} (options waypoints: 2, length: [lo, hi], "
            "completion: 1.0, min_return: 0, max_tries: 200) or {kind: random}."
        )


def _city_episodes(task: str, policy: dict[str, Any], env_kwargs: dict[str, Any],
                   seed: Sequence[int]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool, dict[str, torch.Tensor]]]:
    """Episodes of ``policy`` in the city ``task`` as tensors, forever (one collection
    process), with the poses as the dataset's ``"state"`` (float32 ``[T, STATE_SIZE]``,
    :data:`~vep_torchrl.envs.street_nav.task.STATE_LAYOUT`)."""
    from ..envs.street_nav import build_street_nav

    nav = build_street_nav(task, **env_kwargs)
    for views, rewards, reached, states in nav_episodes(nav, policy, np.random.default_rng(seed)):
        yield (torch.from_numpy(np.stack(views)), torch.tensor(rewards, dtype=torch.float32), reached,
               {STATE: torch.from_numpy(np.stack(states))})


def collect_street_nav(
    path: str,
    tasks: Sequence[str],
    frames_per_task: int,
    *,
    policy: dict[str, Any] | None = None,
    env_kwargs: dict[str, Any] | None = None,
    workers: int = 1,
    chunk_frames: int = 50_000,
    seed: int = 0,
    resume: bool = False,
) -> OfflineDatasetWriter:
    """Collect ``frames_per_task`` frames (whole episodes) of navigation demonstrations in
    each city into ``path``, one task per city, and close the dataset.

    ``policy`` is ``{kind: route, ...}`` (the authors' generator: shortest paths through
    two random waypoints from starts within r hops of the source; the options ``length``,
    ``completion`` and ``min_return`` are the paper's data-quality dials, see
    :class:`RouteDemonstrator`) or ``{kind: random}`` (uniform actions until the horizon).
    ``env_kwargs`` reach :func:`build_street_nav` (``start_radius``, ``milestones``,
    ``displacement``, ``city_seed``, ``max_steps``, ``cache``, ...). Frames are RGB
    ``[3, 84, 84]``; rewards are the MDP's milestones; ``"state"`` holds the agent's pose at
    each frame (float32 ``[8]``: offset from the goal, heading, odometry, distance, next
    milestone; :data:`~vep_torchrl.envs.street_nav.task.STATE_LAYOUT`). ``workers > 1``
    plays in that many processes, each from its own seed, writing episodes in the order they
    finish.

    Args:
        path: the new dataset folder.
        tasks: the cities, one task each (e.g. ``["CMU", "WallStreet"]``, any case).
        frames_per_task: the frames of each task (whole episodes: a task may hold more).
        policy: the navigation policy's spec (default ``{"kind": "route"}``).
        env_kwargs: keyword arguments of :func:`build_street_nav`.
        workers: collection processes.
        chunk_frames: the frames of each seeded segment, one committed chunk each.
        seed: the collection's seed.
        resume: continue an interrupted collection at ``path``.

    Returns:
        the closed :class:`OfflineDatasetWriter`.

    Examples:
        >>> import os
        >>> import tempfile
        >>> from vep_torchrl import OfflineDataset
        >>> from vep_torchrl.collect import collect_street_nav
        >>> path = os.path.join(tempfile.mkdtemp(), "nav")
        >>> _ = collect_street_nav(path, ["cmu"], 20, policy={"kind": "route", "length": [1, 200]})
        >>> ds = OfflineDataset.load(path)
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape  # one whole route
        (193, 1, ['CMU'], (3, 84, 84))
        >>> float(ds.data["next", "reward"].sum()), ds.data["state"].shape, ds.validate()
        (15.0, torch.Size([193, 8]), [])
    """
    from ..envs.street_nav import build_street_nav, canonical_city

    if frames_per_task < 1 or workers < 1:
        raise ValueError(f"frames_per_task and workers must be >= 1, got {frames_per_task}, {workers}.")
    policy = policy or {"kind": "route"}
    env_kwargs = dict(env_kwargs or {})
    names = [canonical_city(c) for c in tasks]
    probe = build_street_nav(names[0], **env_kwargs)  # bad settings fail before anything is written
    next(nav_episodes(probe, policy, np.random.default_rng(0)))
    return collect_tasks(path, names, frames_per_task, _city_episodes, env="StreetNavEnv", benchmark="nav", policy=policy,
                          env_kwargs=env_kwargs, workers=workers, chunk_frames=chunk_frames, seed=seed, resume=resume)

#: ant-maze behaviour policies (see :func:`collect_ant_maze`)
