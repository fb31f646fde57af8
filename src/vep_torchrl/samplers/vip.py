"""VIP's sampling: (start, goal, t, t + 1) inside one episode (Ma et al. 2023, Sec. 4).

As VIP's data loader draws them: an episode uniformly, ``start ~ U[0, L-3]``,
``goal ~ U[start+1, L-1]``, ``t ~ U[start, goal-1]`` and ``t1 = t + 1`` (never past the
goal), for an episode of ``L >= 3`` frames.
"""

from __future__ import annotations

import numpy as np
import torch

from .episodes import EpisodeSampler

__all__ = ["VIPSampler"]


def _uniform_int(u: np.ndarray, low: np.ndarray, count: np.ndarray) -> np.ndarray:
    """Integers uniform in ``[low, low + count)`` (``count >= 1``) from float64 uniforms."""
    return low + np.minimum((u * count).astype(np.int64), count - 1)


class VIPSampler(EpisodeSampler):
    """VIP tuples ``(start, goal, t, t + 1)`` as a ``[B, 4]`` index.

    Episodes are drawn uniformly (as VIP draws videos), among those of at least 3 frames.
    Info entry: ``"horizon"``, the number of steps from ``t`` to the goal.

    Args:
        episode_key, done_key, task_key: where episode bounds and tasks are read.
        draw_ahead: batches drawn per call, see :class:`IndexedSampler`.

    Examples:
        >>> import torch
        >>> from vep_torchrl import VIPSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> rb = data.as_replay_buffer(VIPSampler(), batch_size=32,
        ...                            generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape, bool((batch["episode"] == batch["episode"][:, :1]).all())
        (torch.Size([32, 4]), True)
        >>> start, goal, t, t1 = batch["step"].unbind(-1)
        >>> bool(((start < goal) & (start <= t) & (t < goal) & (t1 == t + 1)).all())
        True
        >>> torch.equal(batch["horizon"][:, 0], goal - t)
        True
    """

    def _build(self, data, storage):
        episodes = self._episodes(data, storage)
        usable = np.flatnonzero(episodes.length >= 3)
        if usable.size == 0:
            raise ValueError(
                f"VIPSampler needs episodes of at least 3 frames; the longest has {int(episodes.length.max())}."
            )
        return episodes, usable

    def _draw(self, ix, batch_size: int, generator) -> tuple[torch.Tensor, dict]:
        episodes, usable = ix
        u = torch.rand(4, batch_size, dtype=torch.float64, generator=generator).numpy()
        episode = usable[_uniform_int(u[0], 0, usable.size)]
        length = episodes.length[episode]
        start = _uniform_int(u[1], 0, length - 2)
        goal = _uniform_int(u[2], start + 1, length - 1 - start)
        t = _uniform_int(u[3], start, goal - start)
        base = episodes.start[episode]
        index = base[:, None] + np.stack([start, goal, t, t + 1], -1)
        return torch.from_numpy(index), {"horizon": torch.from_numpy(goal - t)}
