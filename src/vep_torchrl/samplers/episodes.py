"""The shared base of the samplers that draw frames relative to an anchor's episode."""

from __future__ import annotations

from typing import Any

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers.storages import Storage

from ..data.episode_index import EpisodeIndex
from ..data.schema import DONE, EPISODE, TASK
from .base import IndexedSampler

__all__ = ["EpisodeSampler"]


class EpisodeSampler(IndexedSampler):
    """An :class:`IndexedSampler` whose index starts from the storage's episode bounds.

    Episodes end at ``done_key``, where ``episode_key`` changes, at the end of the storage,
    and at a full ring buffer's write cursor (so no episode spans old and new data).
    A subclass's ``_build`` calls ``self._episodes(data, storage)`` for them (an
    :class:`~vep_torchrl.EpisodeIndex`: ``start``, ``length`` and ``task`` per episode).

    Args:
        episode_key: the episode id entry.
        done_key: the end-of-episode flag entry.
        task_key: the task id entry.
        draw_ahead: batches drawn per call, see :class:`IndexedSampler`.

    Examples:
        A sampler of ``[B, 2]`` (first, last) frames of uniformly drawn episodes:

        >>> import torch
        >>> from vep_torchrl import EpisodeSampler, make_toy_dataset
        >>> class EpisodeEnds(EpisodeSampler):
        ...     def _build(self, data, storage):
        ...         return self._episodes(data, storage)
        ...     def _draw(self, episodes, batch_size, generator):
        ...         pick = torch.randint(len(episodes.start), (batch_size,), generator=generator).numpy()
        ...         first = torch.from_numpy(episodes.start[pick])
        ...         return torch.stack([first, first + torch.from_numpy(episodes.length[pick]) - 1], -1), {}
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> rb = data.as_replay_buffer(EpisodeEnds(), batch_size=8,
        ...                            generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape, bool((batch["episode"][:, 0] == batch["episode"][:, 1]).all())
        (torch.Size([8, 2]), True)
        >>> bool((batch["step"][:, 0] == 0).all()), bool(batch["next", "done"][:, 1].all())
        (True, True)
    """

    def __init__(
        self,
        *,
        episode_key: NestedKey = EPISODE,
        done_key: NestedKey = DONE,
        task_key: NestedKey = TASK,
        draw_ahead: int = 1,
    ):
        super().__init__(draw_ahead=draw_ahead)
        self.episode_key = episode_key
        self.done_key = done_key
        self.task_key = task_key

    def config(self) -> dict[str, Any]:
        return {"episode_key": self.episode_key, "done_key": self.done_key, "task_key": self.task_key, **super().config()}

    def _episodes(self, data: TensorDictBase, storage: Storage) -> EpisodeIndex:
        return EpisodeIndex.from_tensordict(
            data,
            episode_key=self.episode_key,
            done_key=self.done_key,
            task_key=self.task_key,
            cursor=self._ring_cursor(storage),
        )
