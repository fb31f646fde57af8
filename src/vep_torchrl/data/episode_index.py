"""Episode bounds of a flat storage, for batched draws inside and across episodes.

The TCN, VIP and SOM samplers draw frames relative to an anchor's episode. The bounds come
from TorchRL's ``find_start_stop_traj``; this module adds what those samplers share on top:
drawing frames uniformly from per-episode offset ranges, and reaching "another episode of
the same task" or "another task" through one task-grouped numbering of all frames.
Only per-episode arrays are kept (``O(episodes)`` memory, whatever the number of frames).
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.utils import find_start_stop_traj

from .schema import DONE, EPISODE, TASK

__all__ = ["EpisodeIndex", "FrameSet"]


class EpisodeIndex:
    """Where each episode starts, how long it is and which task it belongs to.

    Args:
        start: ``[E]`` first storage row of each episode, increasing.
        length: ``[E]`` number of frames of each episode.
        task: ``[E]`` task id of each episode (default: all 0).

    Frames are also numbered in *task order* (all episodes of task 0, then of task 1, ...,
    each in storage order): task ``t`` owns the range ``task_range(t)`` of that numbering and
    episode ``e`` the range starting at ``grouped_start[e]``, so "a frame of another episode
    of the same task" is a draw from two ranges.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl import EpisodeIndex, make_toy_dataset
        >>> # three episodes: rows 0-2 (task 1), 3-4 (task 0) and 5-8 (task 1)
        >>> index = EpisodeIndex(np.array([0, 3, 5]), np.array([3, 2, 4]), np.array([1, 0, 1]))
        >>> len(index), index.num_frames, index.num_tasks, index.episodes_per_task.tolist()
        (3, 9, 2, [1, 2])
        >>> index.grouped_start.tolist()  # task 0's episode first in the task order
        [2, 0, 5]
        >>> index.grouped_to_row(np.arange(9)).tolist()
        [3, 4, 0, 1, 2, 5, 6, 7, 8]
        >>> index.locate(np.array([0, 4, 8])).tolist()  # the episode of each row
        [0, 1, 2]
        >>> ds = make_toy_dataset(num_tasks=2, episodes_per_task=3, track=4, max_steps=20, size=16)
        >>> episodes = EpisodeIndex.from_tensordict(ds.data)
        >>> episodes.length.tolist(), episodes.task.tolist()
        ([12, 14, 4, 20, 8, 8], [0, 0, 0, 1, 1, 1])
    """

    def __init__(self, start: np.ndarray, length: np.ndarray, task: np.ndarray | None = None):
        self.start = np.asarray(start, dtype=np.int64)
        self.length = np.asarray(length, dtype=np.int64)
        self.task = np.zeros_like(self.start) if task is None else np.asarray(task, dtype=np.int64)
        if not (self.start.shape == self.length.shape == self.task.shape) or self.start.ndim != 1:
            raise ValueError("start, length and task must be 1-D arrays of one length per episode.")
        if self.start.size and (np.any(np.diff(self.start) <= 0) or np.any(self.length <= 0)):
            raise ValueError("episodes must have increasing starts and positive lengths.")
        self.num_tasks = int(self.task.max()) + 1 if self.task.size else 0
        order = np.argsort(self.task, kind="stable")
        self._order = order
        self._grouped_edges = np.concatenate([[0], np.cumsum(self.length[order])])
        self.grouped_start = np.empty_like(self.start)
        self.grouped_start[order] = self._grouped_edges[:-1]
        episodes_per_task = np.bincount(self.task, minlength=self.num_tasks)
        first_episode = np.concatenate([[0], np.cumsum(episodes_per_task)])
        self._task_edges = self._grouped_edges[first_episode]
        self.episodes_per_task = episodes_per_task

    @classmethod
    def from_tensordict(
        cls,
        data: TensorDictBase,
        *,
        episode_key: NestedKey = EPISODE,
        done_key: NestedKey = DONE,
        task_key: NestedKey = TASK,
        cursor: int | None = None,
    ) -> EpisodeIndex:
        """Episodes of a flat ``[N]`` TensorDict.

        An episode ends at a ``done_key`` flag, where ``episode_key`` changes, at the last
        row, and at ``cursor`` (the last row a ring buffer wrote: what follows it is older
        data). Rows need not hold either key, but at least one of the two.
        """
        keys = data.keys(include_nested=True)
        n = len(data)
        end = torch.zeros(n, dtype=torch.bool)
        if done_key not in keys and episode_key not in keys:
            raise KeyError(
                f"the storage holds neither {done_key!r} nor {episode_key!r}: episode bounds need one of them."
            )
        if done_key in keys:
            end |= data.get(done_key).reshape(n, -1).any(-1)
        if episode_key in keys:
            episode = data.get(episode_key).reshape(n)
            end[:-1] |= episode[1:] != episode[:-1]
        if cursor is not None and 0 <= cursor < n:
            end[cursor] = True
        start, _, length = find_start_stop_traj(end=end, at_capacity=False)
        start = start[:, 0].numpy()
        task = data.get(task_key).reshape(n).numpy()[start] if task_key in keys else None
        return cls(start, length.numpy(), task)

    def __len__(self) -> int:
        return self.start.size

    @property
    def num_frames(self) -> int:
        return int(self._grouped_edges[-1])

    def task_range(self, task: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``[begin, end)`` of each task's frames in the task-grouped numbering."""
        return self._task_edges[task], self._task_edges[task + 1]

    def grouped_to_row(self, grouped: np.ndarray) -> np.ndarray:
        """Storage rows of frames given by their task-grouped number."""
        rank = np.searchsorted(self._grouped_edges, grouped, side="right") - 1
        episode = self._order.take(rank, mode="clip")
        return self.start.take(episode) + (grouped - self._grouped_edges.take(rank, mode="clip"))

    def locate(self, row: np.ndarray) -> np.ndarray:
        """Episode of each storage row."""
        return np.searchsorted(self.start, row, side="right") - 1


class FrameSet:
    """Frames chosen by up to two offset ranges per episode, with uniform batched draws.

    Episode ``e`` contributes offsets ``[offset1[e], offset1[e] + count1[e])`` and
    ``[offset2[e], offset2[e] + count2[e])`` (disjoint); every contributed frame is equally
    likely.
    """

    def __init__(
        self,
        episodes: EpisodeIndex,
        offset1: np.ndarray,
        count1: np.ndarray,
        offset2: np.ndarray | int = 0,
        count2: np.ndarray | int = 0,
    ):
        self.episodes = episodes
        e = len(episodes)
        self._o1, self._c1 = np.broadcast_to(offset1, e), np.broadcast_to(count1, e)
        self._o2, self._c2 = np.broadcast_to(offset2, e), np.broadcast_to(count2, e)
        self._edges = np.concatenate([[0], np.cumsum(self._c1 + self._c2)])
        self.size = int(self._edges[-1])

    def sample(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(episode, offset)`` of one frame per float64 uniform in ``u``."""
        if self.size == 0:
            raise RuntimeError("FrameSet.sample: no frame qualifies.")
        target = np.minimum((u * self.size).astype(np.int64), self.size - 1)
        episode = np.searchsorted(self._edges, target, side="right") - 1
        r = target - self._edges[episode]
        c1 = self._c1[episode]
        offset = np.where(r < c1, self._o1[episode] + r, self._o2[episode] + (r - c1))
        return episode, offset

