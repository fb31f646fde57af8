"""Frame stacks for pretraining: each drawn frame becomes its episode's last ``frames`` frames.

The ant-maze encoder sees three consecutive steps of the three cameras stacked on channels
(paper Sec. V: 27 channels), as ``CatFrames(N=3, dim=-3)`` gives it in the env pipeline.
Datasets store one observation per frame; :class:`FrameStackSampler` wraps any sampler and
turns each index ``i`` it draws into ``[i - k + 1, ..., i]``, clamped to the first frame of
``i``'s episode (repeating it, as ``CatFrames`` pads at a reset), and :class:`StackFrames`
merges the drawn ``[..., k, C, H, W]`` pixels into ``[..., k * C, H, W]`` on the buffer's
way out. The wrapped sampler's draws, state and statistics are unchanged.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage
from torchrl.envs.transforms import Transform

from ..data.schema import PIXELS
from .wrapper import SamplerWrapper

__all__ = ["FrameStackSampler", "StackFrames", "episode_starts", "stack_index"]


def episode_starts(episode: torch.Tensor) -> torch.Tensor:
    """For every frame of contiguously stored episodes, the index of its episode's first frame."""
    episode = episode.reshape(-1)
    first = torch.ones_like(episode, dtype=torch.bool)
    first[1:] = episode[1:] != episode[:-1]
    return torch.cummax(torch.where(first, torch.arange(len(episode)), 0), 0).values


def stack_index(index: torch.Tensor, starts: torch.Tensor, frames: int) -> torch.Tensor:
    """``index[..., None]`` widened to ``[i - frames + 1, ..., i]``, clamped to the episode's
    first frame (``starts`` from :func:`episode_starts`): the frames ``CatFrames`` would stack."""
    offsets = torch.arange(1 - frames, 1, device=index.device)
    return torch.maximum(index[..., None] + offsets, starts[index][..., None])


class FrameStackSampler(SamplerWrapper):
    """``sampler``'s draws, each index widened to the last ``frames`` frames of its episode.

    Reads the storage's ``"episode"`` ids (episodes stored contiguously, as
    :class:`OfflineDatasetWriter` writes them) once per storage length.

    Args:
        sampler: the sampler whose draws are widened (any shape of index).
        frames: frames per stack (>= 1), oldest first.

    Examples:
        >>> import torch
        >>> from vep_torchrl import FrameStackSampler, TimeContrastiveSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> sampler = FrameStackSampler(TimeContrastiveSampler(d_thresh=2), frames=3)
        >>> rb = data.as_replay_buffer(sampler, batch_size=4, generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape, batch["pixels"].shape  # [B, 3 roles, 3 frames]
        (torch.Size([4, 3, 3]), torch.Size([4, 3, 3, 1, 84, 84]))
        >>> step = batch["step"]  # consecutive steps of one episode, or the first frame repeated
        >>> bool((batch["episode"] == batch["episode"][..., -1:]).all())
        True
        >>> bool(((step[..., 1:] - step[..., :-1] == 1) | (step[..., 1:] == 0)).all())
        True
    """

    _own = ("sampler", "frames", "_starts")

    def __init__(self, sampler: Sampler, frames: int):
        if int(frames) != frames or frames < 1:
            raise ValueError(f"frames must be an integer >= 1, got {frames!r}.")
        super().__init__(sampler)
        self.frames = int(frames)
        self._starts: tuple[int, torch.Tensor] | None = None

    def _invalidate(self) -> None:
        self._starts = None

    def _episode_starts(self, storage: Storage) -> torch.Tensor:
        if self._starts is None or self._starts[0] != len(storage):
            self._starts = (len(storage), episode_starts(storage[: len(storage)]["episode"]))
        return self._starts[1]

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        index, info = self.sampler.sample(storage, batch_size)
        index = torch.as_tensor(index)
        return stack_index(index, self._episode_starts(storage), self.frames), info


class StackFrames(Transform):
    """Merge the ``frames`` axis of a :class:`FrameStackSampler` batch: ``in_keys`` images
    ``[..., k, C, H, W]`` become ``[..., k * C, H, W]`` (oldest first, the channel order
    ``CatFrames(dim=-3)`` gives), every other entry is the newest frame's.

    Args:
        frames: the stack size, that of the :class:`FrameStackSampler`.
        in_keys: the image entries to merge.

    Examples:
        >>> import torch
        >>> from vep_torchrl import FrameStackSampler, StackFrames, TimeContrastiveSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> sampler = FrameStackSampler(TimeContrastiveSampler(d_thresh=2), frames=3)
        >>> rb = data.as_replay_buffer(sampler, batch_size=4, generator=torch.Generator().manual_seed(0),
        ...                            transform=StackFrames(3))
        >>> batch = rb.sample()
        >>> batch.shape, batch["pixels"].shape  # 3 frames of 1 channel: 3 channels
        (torch.Size([4, 3]), torch.Size([4, 3, 3, 84, 84]))
        >>> stacks = data.data[sampler.sample(rb.storage, 4)[0]]  # [4, 3, 3] frames, the newest last
        >>> torch.equal(StackFrames(3)(stacks)["pixels"], stacks["pixels"].flatten(-4, -3))
        True
    """

    def __init__(self, frames: int, in_keys=(PIXELS,)):
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.frames = int(frames)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_size[-1:] != torch.Size([self.frames]):
            raise ValueError(f"StackFrames({self.frames}) needs batches whose last dimension is {self.frames} (a FrameStackSampler's), got {tuple(tensordict.batch_size)}.")
        out = tensordict[..., -1]
        for key in self.in_keys:
            out.set(key, tensordict.get(key).flatten(-4, -3))
        return out

    _call = forward
