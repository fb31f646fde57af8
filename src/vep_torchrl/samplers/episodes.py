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
