"""SOM triplets: the positive from the anchor's discounted state occupancy (paper Sec. III).

"State occupancy measure at a specific instant t is a truncated geometric distribution
Geo_t^H(1 - gamma) with probability mass re-distributed over the interval [t, H]" (Eysenbach
et al. 2022, contrastive RL): the positive is ``t + k`` with ``P(k) ∝ gamma**(k - 1)`` for
``k = 1 .. H - t``; the negative is a frame of another episode (of the same task or any).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from ..data.episode_index import EpisodeIndex, FrameSet
from ..data.segments import draw_from_segments
from .episodes import EpisodeSampler

__all__ = ["OccupancySampler", "truncated_geometric"]

_NEGATIVES = ("other_episode", "same_task", "other_task")


def truncated_geometric(u: np.ndarray, horizon: np.ndarray, gamma: float) -> np.ndarray:
    """Offsets ``k`` in ``[1, horizon]`` with ``P(k) ∝ gamma**(k-1)``, by inverting the CDF.

    ``P(k <= m) = (1 - gamma**m) / (1 - gamma**horizon)``; ``gamma = 1`` is uniform.
    TorchRL's ``SubgoalTriplet`` clamps a geometric draw at the horizon instead, which piles
    the excess mass on the last frame; SOM renormalises, so it is drawn here.

    Args:
        u: uniforms in ``[0, 1)``.
        horizon: the largest offset of each draw (>= 1), broadcast with ``u``.
        gamma: the geometric ratio, in (0, 1].

    Returns:
        int64 offsets, the shape of ``u``.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.samplers import truncated_geometric
        >>> truncated_geometric(np.array([0.0, 0.5, 0.99]), np.array([4, 4, 4]), 1.0)  # uniform in 1..4
        array([1, 3, 4])

        On an even grid of uniforms, the share of each offset is its probability,
        ``P(1) = 0.5 / (1 - 0.5**5)`` for ``gamma = 0.5`` and ``horizon = 5``:

        >>> u = (np.arange(100_000) + 0.5) / 100_000
        >>> k = truncated_geometric(u, np.full(u.shape, 5), 0.5)
        >>> int(k.min()), int(k.max()), round(float((k == 1).mean()), 3), round(0.5 / (1 - 0.5**5), 3)
        (1, 5, 0.516, 0.516)
    """
    horizon = np.asarray(horizon)
    if gamma == 1.0:
        k = 1 + (u * horizon).astype(np.int64)
    else:
        mass = -np.expm1(horizon * math.log(gamma))  # 1 - gamma**horizon
        k = 1 + np.floor(np.log1p(-u * mass) / math.log(gamma)).astype(np.int64)
    return np.clip(k, 1, horizon)


@dataclass
class _SOMIndex:
    episodes: EpisodeIndex
    anchors: FrameSet


class OccupancySampler(EpisodeSampler):
    """State-occupancy (SOM) triplets as a ``[B, 3]`` index.

    The anchor is uniform over the frames that have a future in their episode, the
    positive follows it by a truncated geometric number of steps, and the negative is
    uniform over the frames of other episodes: of any task (``"other_episode"``, the
    default), of the anchor's task (``"same_task"``) or of other tasks (``"other_task"``).

    Info entry: ``"positive_offset"`` (``t_p - t_a``).

    Args:
        gamma: discount of the occupancy measure (0.9 in the VEP authors' code; 1 is uniform
            over the rest of the episode).
        negative: where negatives come from, see above.
        episode_key, done_key, task_key: where episode bounds and tasks are read.
        draw_ahead: batches drawn per call, see :class:`IndexedSampler`.

    Examples:
        >>> import torch
        >>> from vep_torchrl import OccupancySampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> rb = data.as_replay_buffer(OccupancySampler(gamma=0.9), batch_size=32,
        ...                            generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape
        torch.Size([32, 3])
        >>> episode, step = batch["episode"], batch["step"]
        >>> # the positive follows the anchor in its episode, the negative is of another episode
        >>> bool((episode[:, 1] == episode[:, 0]).all()), bool((episode[:, 2] != episode[:, 0]).all())
        (True, True)
        >>> offset = batch["positive_offset"][:, 0]
        >>> torch.equal(offset, step[:, 1] - step[:, 0]), bool((offset >= 1).all())
        (True, True)
    """

    def __init__(
        self,
        gamma: float = 0.9,
        *,
        negative: Literal["other_episode", "same_task", "other_task"] = "other_episode",
        **keys,
    ):
        super().__init__(**keys)
        if not 0.0 < float(gamma) <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma!r}.")
        if negative not in _NEGATIVES:
            raise ValueError(f"negative must be one of {_NEGATIVES}, got {negative!r}.")
        self.gamma = float(gamma)
        self.negative = negative

    def config(self) -> dict[str, Any]:
        return {"gamma": self.gamma, "negative": self.negative, **super().config()}

    def _build(self, data, storage) -> _SOMIndex:
        episodes = self._episodes(data, storage)
        anchors = FrameSet(episodes, 0, episodes.length - 1)
        if anchors.size == 0:
            raise ValueError("OccupancySampler needs an episode of at least 2 frames; every episode has one.")
        tasks_with_anchors = np.unique(episodes.task[episodes.length >= 2])
        if self.negative == "other_episode" and len(episodes) < 2:
            raise ValueError("negative='other_episode' needs at least two episodes; the storage holds one.")
        if self.negative == "same_task":
            alone = [int(t) for t in tasks_with_anchors if episodes.episodes_per_task[t] < 2]
            if alone:
                raise ValueError(
                    f"negative='same_task' needs two episodes per task; task(s) {alone} have one. "
                    "Use negative='other_episode' or add episodes."
                )
        if self.negative == "other_task" and np.count_nonzero(episodes.episodes_per_task) < 2:
            raise ValueError("negative='other_task' needs at least two tasks; the storage holds one.")
        return _SOMIndex(episodes, anchors)

    def _draw(self, ix: _SOMIndex, batch_size: int, generator) -> tuple[torch.Tensor, dict]:
        u = torch.rand(3, batch_size, dtype=torch.float64, generator=generator).numpy()
        ep = ix.episodes
        episode, a = ix.anchors.sample(u[0])
        length = ep.length[episode]
        k = truncated_geometric(u[1], length - 1 - a, self.gamma)
        own = ep.grouped_start[episode]  # the anchor's episode in task-grouped numbering
        own_end = own + length
        total = ep.num_frames
        if self.negative == "other_task":
            begin, end = ep.task_range(ep.task[episode])
            grouped, _ = draw_from_segments(0, begin, end, total - end, u[2])
        else:
            begin, end = ep.task_range(ep.task[episode]) if self.negative == "same_task" else (0, total)
            grouped, _ = draw_from_segments(begin, own - begin, own_end, end - own_end, u[2])
        base = ep.start[episode]
        index = np.stack([base + a, base + a + k, ep.grouped_to_row(grouped)], -1)
        return torch.from_numpy(index), {"positive_offset": torch.from_numpy(k)}
