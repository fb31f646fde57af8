"""The VEP authors' temporal variant of the value sampler (docs/reference.md, The authors' code).

In the authors' code (``prtr4gym:dataclass/VEPContSingleChan.py``) the anchor is any frame
with a value > 0, its positive a *later* frame of the same episode at most ``max_len`` steps
ahead whose value is at most ``V + v_thresh``, and its negative a frame of the same episode
beyond the positive. For each further task, the frame whose value is nearest the anchor's
is drawn, with its own positive and negative the same way; all anchors and positives of a
sample share one label in the authors' contrastive loss.

Fixed here: the nearest value is really the nearest (the code's ``bisect_left`` failed above
a task's maximum and never chose a smaller value), and every draw stays inside its episode.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict.utils import NestedKey

from ..data.episode_index import EpisodeIndex
from ..data.schema import DONE, EPISODE, TASK, VALUE
from ..data.segments import draw_from_segments
from ..data.value_index import ValueIndex
from ..data.values import MonteCarloValue
from .episodes import EpisodeSampler
from .storage_values import read_values, value_token

__all__ = ["TemporalValueSampler"]


@dataclass
class _TemporalIndex:
    values: ValueIndex
    episodes: EpisodeIndex
    frame_value: np.ndarray  # [N] float32, the value of every storage row
    tasks: np.ndarray  # task ids with valued frames


class TemporalValueSampler(EpisodeSampler):
    """The authors' temporal VEP sampler: a ``[B, S, 3]`` index for ``S = tasks_per_sample``.

    Row ``s`` of a sample is (anchor, positive, negative) from its ``s``-th task: task 0 is
    drawn uniformly and its anchor uniformly among its valued frames; the other ``S - 1``
    tasks are distinct, drawn uniformly, and their anchors have the value nearest the first
    anchor's (uniform among ties). Samples whose anchors admit no positive or negative are
    redrawn, at most ``max_redraws`` times. Info: ``"g"`` (the first anchor's value) and
    ``"sampled_task"``.

    Args:
        v_thresh: largest value increase from anchor to positive; ``None`` for no bound
            (the authors' ``--temperature -1``).
        max_len: the positive is 1 to ``max_len`` steps after the anchor (1, 2 or 4 there).
        tasks_per_sample: ``S`` (2 in the authors' runs).
        value_key: the Monte Carlo value entry (``"mc_value"``).
        task_key, episode_key, done_key: where tasks and episode bounds are read.
        values: a :class:`~vep_torchrl.MonteCarloValue` used to compute values from the
            storage's rewards when it holds no ``value_key``.
        max_redraws: rounds of redraws before an error.
        draw_ahead: batches drawn per call, see :class:`IndexedSampler`.

    Examples:
        >>> import torch
        >>> from vep_torchrl import TemporalValueSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> data = data.add_values(gamma=0.95, reset_on_reward=True)
        >>> sampler = TemporalValueSampler(v_thresh=0.1, max_len=2, tasks_per_sample=2)
        >>> rb = data.as_replay_buffer(sampler, batch_size=8, generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape  # [B, S, (anchor, positive, negative)]
        torch.Size([8, 2, 3])
        >>> value, step = batch["mc_value"], batch["step"]
        >>> bool((batch["episode"] == batch["episode"][..., :1]).all())  # each row in one episode
        True
        >>> ahead = step[..., 1] - step[..., 0]  # the positive: 1 to max_len steps on, value within v_thresh
        >>> bool(((ahead >= 1) & (ahead <= 2)).all()), bool((value[..., 1] <= value[..., 0] + 0.1).all())
        (True, True)
        >>> task = batch["task"]  # the negative beyond the positive; the rows' tasks differ
        >>> bool((step[..., 2] > step[..., 1]).all()), bool((task[:, 0] != task[:, 1]).all())
        (True, True)
    """

    def __init__(
        self,
        v_thresh: float | None = 0.1,
        *,
        max_len: int = 1,
        tasks_per_sample: int = 2,
        value_key: NestedKey = VALUE,
        task_key: NestedKey = TASK,
        episode_key: NestedKey = EPISODE,
        done_key: NestedKey = DONE,
        values: MonteCarloValue | None = None,
        max_redraws: int = 16,
        draw_ahead: int = 1,
    ):
        super().__init__(episode_key=episode_key, done_key=done_key, task_key=task_key, draw_ahead=draw_ahead)
        if v_thresh is not None and not float(v_thresh) > 0.0:
            raise ValueError(f"v_thresh must be > 0 or None (unbounded), got {v_thresh!r}.")
        if int(max_len) != max_len or max_len < 1:
            raise ValueError(f"max_len must be an integer >= 1, got {max_len!r}.")
        if int(tasks_per_sample) != tasks_per_sample or tasks_per_sample < 1:
            raise ValueError(f"tasks_per_sample must be an integer >= 1, got {tasks_per_sample!r}.")
        if max_redraws < 1:
            raise ValueError(f"max_redraws must be >= 1, got {max_redraws}.")
        self.v_thresh = None if v_thresh is None else float(v_thresh)
        self.max_len = int(max_len)
        self.tasks_per_sample = int(tasks_per_sample)
        self.value_key = value_key
        self.values = values
        self.max_redraws = int(max_redraws)

    def config(self) -> dict[str, Any]:
        return {
            "v_thresh": self.v_thresh,
            "max_len": self.max_len,
            "tasks_per_sample": self.tasks_per_sample,
            "value_key": self.value_key,
            "values": None if self.values is None else self.values.config(),
            "max_redraws": self.max_redraws,
            **super().config(),
        }

    def _cache_token(self, storage) -> Any:
        return value_token(storage, self.value_key)

    def _build(self, data, storage) -> _TemporalIndex:
        value, task = read_values(data, self.value_key, self.task_key, self.values, self._ring_cursor(storage))
        index = ValueIndex(value, task)
        tasks = np.flatnonzero(index.sizes.numpy() > 0)
        if tasks.size < self.tasks_per_sample:
            raise ValueError(
                f"tasks_per_sample={self.tasks_per_sample} but only {tasks.size} task(s) have frames with a "
                "value > 0; lower tasks_per_sample."
            )
        return _TemporalIndex(index, self._episodes(data, storage), value.float().numpy(), tasks)

    def _draw_tasks(self, ix: _TemporalIndex, b: int, generator) -> np.ndarray:
        """``[b, S]`` distinct tasks per sample (a random permutation's first S entries)."""
        keys = torch.rand(b, ix.tasks.size, generator=generator).numpy()
        return ix.tasks[np.argsort(keys, axis=1)[:, : self.tasks_per_sample]]

    def _anchors(self, ix: _TemporalIndex, tasks: np.ndarray, u: np.ndarray) -> np.ndarray:
        """``[b, S]`` anchor rows: uniform in task 0, nearest in value in the others."""
        vi = ix.values
        first = vi.draw_valued(tasks[:, 0], u[:, 0])
        others = vi.draw_nearest(tasks[:, 1:], first.value[:, None], u[:, 1:])
        return np.concatenate([first.index[:, None], others.index], 1)

    def _positives_negatives(self, ix: _TemporalIndex, anchor: np.ndarray, u: np.ndarray, w: np.ndarray):
        """Positive and negative rows for anchor rows (any shape), and whether both exist."""
        ep = ix.episodes
        episode = ep.locate(anchor)
        last = ep.start[episode] + ep.length[episode] - 1  # the episode's last row
        ahead = anchor[..., None] + np.arange(1, self.max_len + 1)
        ok = ahead <= last[..., None]
        if self.v_thresh is not None:
            bound = ix.frame_value[anchor] + np.float32(self.v_thresh)
            ok &= ix.frame_value.take(ahead, mode="clip") <= bound[..., None]
        count = ok.sum(-1)
        pick = np.minimum((u * count).astype(np.int64), np.maximum(count - 1, 0))
        # the pick-th True of each row: first column where the running count exceeds pick
        column = np.argmax(np.cumsum(ok, -1) > pick[..., None], -1)
        positive = anchor + 1 + column
        negative, found = draw_from_segments(positive + 1, last - positive, 0, 0, w)
        return positive, negative, (count > 0) & found

    def _draw(self, ix: _TemporalIndex, batch_size: int, generator) -> tuple[torch.Tensor, dict]:
        s = self.tasks_per_sample
        tasks = self._draw_tasks(ix, batch_size, generator)
        index = np.empty((batch_size, s, 3), dtype=np.int64)
        rows = np.arange(batch_size)
        for _ in range(self.max_redraws + 1):
            u = torch.rand(3, rows.size, s, dtype=torch.float64, generator=generator).numpy()
            anchor = self._anchors(ix, tasks[rows], u[0])
            positive, negative, ok = self._positives_negatives(ix, anchor, u[1], u[2])
            index[rows] = np.stack([anchor, positive, negative], -1)
            good = ok.all(-1)
            rows = rows[~good]
            if rows.size == 0:
                break
            self.stats["redraws"] += rows.size
            tasks[rows] = self._draw_tasks(ix, rows.size, generator)
        else:
            raise RuntimeError(
                f"{rows.size} samples found no later frame within max_len={self.max_len} steps and "
                f"v_thresh={self.v_thresh} after {self.max_redraws} redraws: episodes are too short or "
                "values rise too fast. Raise max_len or v_thresh (None: unbounded)."
            )
        g = torch.from_numpy(ix.frame_value[index[:, 0, 0]])
        sampled = torch.from_numpy(tasks)[:, :, None].expand(batch_size, s, 3)
        return torch.from_numpy(index), {"g": g, "sampled_task": sampled}
