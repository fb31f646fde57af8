"""A small generated dataset whose Monte Carlo value is visible in the frames.

Each episode is a suboptimal random walk of a marker up a vertical track towards a goal
line: a step up with probability ``p_up``, down otherwise. Reaching the goal gives reward 1
and ends the episode; episodes that run out of time are truncated without a reward, so a
dataset holds both successes and failures, like the paper's suboptimal demonstrations.
The value of a frame is therefore a function of the marker's height, while each task
draws the track with its own background pattern, brightness and marker shape: a
representation that relates frames across tasks by value must ignore those.

It needs no environment and no download, so the README's demo and the tests can use it.
"""

from __future__ import annotations

import os

import torch

from .dataset import OfflineDataset
from .schema import TaskInfo
from .writer import OfflineDatasetWriter

__all__ = ["make_toy_dataset", "render_toy_frames"]


def render_toy_frames(height: torch.Tensor, task: int, size: int = 84, track: int = 20) -> torch.Tensor:
    """uint8 ``[T, 1, size, size]`` frames of a marker at ``height`` (0..track) for ``task``."""
    ys = torch.arange(size).view(1, size, 1)
    xs = torch.arange(size).view(1, 1, size)
    period = 5 + 3 * (task % 4)
    base = 40 + 50 * (task % 3)
    stripes = ((xs + ys * (task % 2)) // period) % 2
    frame = (base + 30 * stripes).expand(height.numel(), size, size).clone()
    goal_row = size // 10
    frame[:, goal_row : goal_row + 2, :] = 250
    margin = size // 10
    span = size - 3 * margin
    row = (size - 2 * margin - (height.float() / track) * span).long().view(-1, 1, 1)
    half = 3 + task % 3
    col = size // 2 + (task % 5 - 2) * (size // 8)
    marker = ((ys - row).abs() <= half) & ((xs - col).abs() <= half)
    if task % 2:  # a diamond instead of a square
        marker &= ((ys - row).abs() + (xs - col).abs()) <= half
    frame = torch.where(marker, torch.full_like(frame, 255 - 20 * (task % 3)), frame)
    return frame.to(torch.uint8).unsqueeze(1)


def make_toy_dataset(
    num_tasks: int = 2,
    episodes_per_task: int = 20,
    *,
    track: int = 20,
    max_steps: int = 100,
    size: int = 84,
    seed: int = 0,
    path: str | os.PathLike | None = None,
) -> OfflineDataset:
    """Generate the toy dataset (deterministic for a given ``seed``): random walks of a
    marker up a track, one task per drawing style (see the module docstring).

    Args:
        num_tasks: the number of tasks (``toy_0``, ``toy_1``, ...).
        episodes_per_task: the episodes of each task.
        track: the height of the goal; reaching it gives reward 1 and ends the episode.
        max_steps: the frames after which an episode is truncated without a reward.
        size: frames are uint8 ``[1, size, size]``.
        seed: seeds the walks.
        path: a folder to write the dataset to (``None``: in memory).

    Returns:
        an :class:`OfflineDataset` of whole episodes, with the marker's height as ``"state"``
        (float32 ``[N, 1]``) and no values yet (see :meth:`OfflineDataset.add_values`).

    Examples:
        >>> from vep_torchrl import make_toy_dataset
        >>> ds = make_toy_dataset(num_tasks=2, episodes_per_task=3, track=4, max_steps=20, size=16, seed=0)
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape
        (66, 6, ['toy_0', 'toy_1'], (1, 16, 16))
        >>> int(ds.data["next", "terminated"].sum())  # episodes that reached the goal
        5
        >>> ds.data["state"][:6, 0].tolist()  # the marker's height along the first episode
        [0.0, 1.0, 0.0, 1.0, 2.0, 3.0]
        >>> ds.validate()
        []
    """
    if num_tasks < 1 or episodes_per_task < 1:
        raise ValueError("num_tasks and episodes_per_task must be >= 1.")
    gen = torch.Generator().manual_seed(seed)
    tasks = [
        TaskInfo(
            name=f"toy_{t}",
            env="vep_torchrl.data.toy",
            behaviour_policy=f"random walk, p_up={0.6 + 0.04 * (t % 3):.2f}",
            seed=seed,
        )
        for t in range(num_tasks)
    ]
    writer = OfflineDatasetWriter(
        path, tasks, extra_metadata={"generator": "make_toy_dataset", "track": track, "max_steps": max_steps}
    )
    with writer:  # on an error the lock is released
        for t in range(num_tasks):
            p_up = 0.6 + 0.04 * (t % 3)
            for _ in range(episodes_per_task):
                moves = torch.where(torch.rand(max_steps, generator=gen) < p_up, 1, -1)
                height = torch.cumsum(moves, 0).clamp(min=0)
                height = torch.cat([torch.zeros(1, dtype=torch.long), height[:-1]])
                reached = (height >= track - 1) & (moves == 1)
                success = bool(reached.any())
                length = int(reached.nonzero()[0]) + 1 if success else max_steps
                height = height[:length].clamp(max=track)
                reward = torch.zeros(length)
                if success:
                    reward[-1] = 1.0
                writer.add_episode(
                    render_toy_frames(height, t, size=size, track=track),
                    reward,
                    task=t,
                    terminated=success,
                    extra={"state": height.float().unsqueeze(-1)},
                )
        return writer.close()
