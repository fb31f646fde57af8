"""Collecting Atari shooters: ``num_envs`` copies of a game (each an
:class:`~vep_torchrl.envs.atari_ale.AtariShooterPlayer`, whose frames are
``AtariShooterEnv``'s) step together under a behaviour policy (:mod:`.policies`); every
finished episode is written whole (pixels, unclipped rewards, terminated / truncated, the
emulator's RAM as ``"state"``; no actions)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from ..data.schema import TaskInfo
from ..data.writer import OfflineDatasetWriter
from ..envs import AtariShooterPlayer, shooter_game
from .common import BY_SEGMENT, episodes_from_workers, fill_tasks
from .policies import make_policy

__all__ = ["collect_atari", "play_episodes"]


def play_episodes(
    game: str,
    num_envs: int,
    policy: dict[str, Any],
    seed: Sequence[int] | int,
    *,
    sticky_actions: float = 0.0,
    max_episode_frames: int = 108_000,
) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool, dict[str, torch.Tensor]]]:
    """Finished episodes of ``game`` under ``policy``, forever: ``(pixels [T, 1, 84, 84],
    unclipped rewards [T], terminated, {"state": RAM [T, 128]})``, the RAM (uint8) the
    emulator held at each frame; ``seed`` seeds the players and the policy, so the same seed
    plays the same episodes.

    Args:
        game: a shooter game (e.g. ``"SpaceInvaders"``).
        num_envs: the number of players stepped together.
        policy: the behaviour policy's spec (see :func:`make_policy`).
        seed: seeds the players and the policy (an int or a sequence of ints).
        sticky_actions: ALE's repeat-action probability.
        max_episode_frames: emulator frames after which an episode is truncated.

    Returns:
        an endless generator of episodes, in the order they finish; close it when done.

    Examples:
        >>> import torch
        >>> from vep_torchrl.collect import play_episodes
        >>> episodes = play_episodes("SpaceInvaders", 1, {"kind": "random"}, seed=0, max_episode_frames=50)
        >>> pixels, rewards, terminated, extra = next(episodes)
        >>> episodes.close()
        >>> pixels.shape, pixels.dtype, rewards.shape, extra["state"].shape, extra["state"].dtype
        (torch.Size([13, 1, 84, 84]), torch.uint8, torch.Size([13]), torch.Size([13, 128]), torch.uint8)
        >>> terminated  # cut at 50 emulator frames: truncated
        False
        >>> again = next(play_episodes("SpaceInvaders", 1, {"kind": "random"}, seed=0, max_episode_frames=50))
        >>> torch.equal(again[0], pixels)  # the same seed plays the same episode
        True
    """
    rng = np.random.default_rng(seed)
    players = [AtariShooterPlayer(game, int(s), sticky_actions=sticky_actions, max_episode_frames=max_episode_frames)
               for s in rng.integers(2**31, size=num_envs)]
    actor = make_policy(policy, num_envs, rng, game)
    frames = [[p.reset()] for p in players]
    states = [[p.ram()] for p in players]
    rewards: list[list[float]] = [[] for _ in range(num_envs)]
    actor.begin(np.ones(num_envs, dtype=bool))
    while True:
        pixels = torch.from_numpy(np.stack([f[-1] for f in frames])).unsqueeze(1)
        actions = actor.act(pixels, players)
        ended = np.zeros(num_envs, dtype=bool)
        for i, player in enumerate(players):
            frame, reward, terminated, truncated = player.step(int(actions[i]))
            rewards[i].append(reward)
            if terminated or truncated:
                yield (torch.from_numpy(np.stack(frames[i])).unsqueeze(1), torch.tensor(rewards[i], dtype=torch.float32),
                       terminated, {"state": torch.from_numpy(np.stack(states[i]))})
                frames[i], states[i], rewards[i] = [player.reset()], [player.ram()], []
                ended[i] = True
            else:
                frames[i].append(frame)
                states[i].append(player.ram())
        if ended.any():
            actor.begin(ended)


def collect_atari(
    path: str,
    tasks: Sequence[str],
    frames_per_task: int,
    *,
    policy: dict[str, Any] | None = None,
    num_envs: int = 8,
    workers: int = 1,
    sticky_actions: float = 0.0,
    max_episode_frames: int = 108_000,
    chunk_frames: int = 50_000,
    seed: int = 0,
    resume: bool = False,
) -> OfflineDatasetWriter:
    """Collect ``frames_per_task`` frames (whole episodes) of each game into ``path`` and
    close the dataset; returns the closed writer (``OfflineDataset.load(path)`` reads it).

    ``workers > 1`` plays in that many processes (``num_envs`` split between them) and
    writes their episodes in the order they finish: the same seed then gives the same
    episodes per worker, but which of them make the budget depends on timing.

    Args:
        path: the new dataset folder.
        tasks: the shooter games, one task each (e.g. ``["SpaceInvaders", "Phoenix"]``).
        frames_per_task: the frames of each task (whole episodes: a task may hold a few more).
        policy: the behaviour policy's spec (default ``{"kind": "random"}``, see :func:`make_policy`).
        num_envs: the players stepped together.
        workers: collection processes (must divide ``num_envs``).
        sticky_actions: ALE's repeat-action probability.
        max_episode_frames: emulator frames after which an episode is truncated.
        chunk_frames: the frames of each seeded segment, one committed chunk each.
        seed: the collection's seed.
        resume: continue an interrupted collection at ``path`` (redoing only missing chunks).

    Returns:
        the closed :class:`OfflineDatasetWriter`.

    Examples:
        >>> import os
        >>> import tempfile
        >>> from vep_torchrl import OfflineDataset
        >>> from vep_torchrl.collect import collect_atari
        >>> path = os.path.join(tempfile.mkdtemp(), "atari")
        >>> writer = collect_atari(path, ["SpaceInvaders"], 20, num_envs=1, max_episode_frames=20, seed=0)
        >>> ds = OfflineDataset.load(path)
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape
        (20, 4, ['SpaceInvaders'], (1, 84, 84))
        >>> ds.data["state"].shape, ds.validate()  # the RAM beside each frame
        (torch.Size([20, 128]), [])
    """
    if frames_per_task < 1 or num_envs < 1:
        raise ValueError(f"frames_per_task and num_envs must be >= 1, got {frames_per_task}, {num_envs}.")
    if workers < 1 or num_envs % workers:
        raise ValueError(f"workers must be >= 1 and divide num_envs ({num_envs}), got {workers}.")
    policy = policy or {"kind": "random"}
    names = [shooter_game(g).name for g in tasks]
    tasks = [
        TaskInfo(name=n, env=f"AtariShooterPlayer({n!r}, sticky_actions={sticky_actions})", behaviour_policy=repr(policy), seed=seed)
        for n in names
    ]
    for name in names:  # a bad spec (or a missing agent) fails before anything is written
        make_policy(policy, 1, np.random.default_rng(0), name)
    writer = OfflineDatasetWriter(
        path, tasks, chunk_frames=BY_SEGMENT, resume=resume,
        extra_metadata={"collector": "vep collect", "policy": policy, "frames_per_task": frames_per_task,
                        "num_envs": num_envs, "workers": workers, "seed": seed, "chunk_frames": chunk_frames},
    )

    def episodes(task: int, segment: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool, dict[str, torch.Tensor]]]:
        kwargs = {"game": names[task], "num_envs": num_envs, "policy": policy, "seed": [seed, task, segment],
                  "sticky_actions": sticky_actions, "max_episode_frames": max_episode_frames}
        if workers == 1:
            return play_episodes(**kwargs)
        per = [{**kwargs, "num_envs": num_envs // workers, "seed": [*kwargs["seed"], k]} for k in range(workers)]
        return episodes_from_workers(play_episodes, names[task], per)

    with writer:  # closed when full; on an error the lock is released and the committed chunks stay
        fill_tasks(writer, frames_per_task, chunk_frames, episodes)
    return writer
