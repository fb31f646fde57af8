"""TCN triplets: the positive close in time to the anchor, the negative farther away.

Paper Sec. III (Time Contrastive Learning, Sermanet et al. 2018): "sampling the positive
within a certain margin distance d_thresh from the anchor and a negative anywhere from the
positive to the end of the trajectory", so that ``|t_n - t_a| > |t_p - t_a|``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from ..data.episode_index import EpisodeIndex, FrameSet
from ..data.segments import draw_from_segments
from .episodes import EpisodeSampler

__all__ = ["TimeContrastiveSampler"]


@dataclass
class _TCNIndex:
    episodes: EpisodeIndex
    anchors: FrameSet


class TimeContrastiveSampler(EpisodeSampler):
    """Time-contrastive (TCN) triplets inside one episode, as a ``[B, 3]`` index.

    All three frames come from one episode. The positive is uniform among the frames at
    most ``d_thresh`` steps from the anchor (either side); the negative is uniform among the
    frames farther from the anchor than the positive (the paper's rule), or, with
    ``neg_radius``, farther than ``neg_radius`` steps (Sermanet et al.: ``pos_radius`` 6,
    ``neg_radius`` 12). Only anchors that admit such a triplet are drawn, uniformly over
    the storage; a positive is drawn only if some negative lies beyond it.

    Info entries: ``"positive_offset"`` (``t_p - t_a``) and ``"negative_offset"``
    (``t_n - t_a``).

    Args:
        d_thresh: largest anchor-positive distance in steps (>= 1).
        neg_radius: negatives are farther than this many steps (``None``: farther than the
            positive).
        same_side: the negative lies on the positive's side of the anchor (the VEP
            authors' TCN baseline); needs ``neg_radius=None``.
        episode_key, done_key, task_key: where episode bounds and tasks are read.
        draw_ahead: batches drawn per call, see :class:`IndexedSampler`.

    Examples:
        >>> import torch
        >>> from vep_torchrl import TimeContrastiveSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> rb = data.as_replay_buffer(TimeContrastiveSampler(d_thresh=2), batch_size=32,
        ...                            generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape, bool((batch["episode"] == batch["episode"][:, :1]).all())
        (torch.Size([32, 3]), True)
        >>> step = batch["step"]
        >>> to_positive, to_negative = (step[:, 1] - step[:, 0]).abs(), (step[:, 2] - step[:, 0]).abs()
        >>> bool(((to_positive >= 1) & (to_positive <= 2)).all()), bool((to_negative > to_positive).all())
        (True, True)
        >>> torch.equal(batch["positive_offset"][:, 0], step[:, 1] - step[:, 0])
        True
    """

    def __init__(self, d_thresh: int = 1, *, neg_radius: int | None = None, same_side: bool = False, **keys):
        super().__init__(**keys)
        if int(d_thresh) != d_thresh or d_thresh < 1:
            raise ValueError(f"d_thresh must be an integer >= 1, got {d_thresh!r}.")
        if neg_radius is not None and (int(neg_radius) != neg_radius or neg_radius < d_thresh):
            raise ValueError(f"neg_radius must be an integer >= d_thresh ({d_thresh}), got {neg_radius!r}.")
        if same_side and neg_radius is not None:
            raise ValueError("same_side=True applies to negatives farther than the positive: leave neg_radius=None.")
        self.d_thresh = int(d_thresh)
        self.neg_radius = None if neg_radius is None else int(neg_radius)
        self.same_side = bool(same_side)

    def config(self) -> dict[str, Any]:
        return {"d_thresh": self.d_thresh, "neg_radius": self.neg_radius, "same_side": self.same_side, **super().config()}

    def _build(self, data, storage) -> _TCNIndex:
        episodes = self._episodes(data, storage)
        # An anchor at offset a needs a frame farther than r from it, with r = neg_radius or,
        # for "farther than the positive", r = 1 (the closest positive): a > r or a < L-1-r.
        r = 1 if self.neg_radius is None else self.neg_radius
        length = episodes.length
        count1 = np.maximum(length - 1 - r, 0)
        offset2 = np.maximum(r + 1, count1)
        anchors = FrameSet(episodes, 0, count1, offset2, np.maximum(length - offset2, 0))
        if anchors.size == 0:
            raise ValueError(
                f"no episode is long enough for {self!r}: a triplet needs an episode of at least "
                f"{r + 2} frames (the longest has {int(length.max())}). Lower neg_radius or use longer episodes."
            )
        return _TCNIndex(episodes, anchors)

    def _draw(self, ix: _TCNIndex, batch_size: int, generator) -> tuple[torch.Tensor, dict]:
        u = torch.rand(3, batch_size, dtype=torch.float64, generator=generator).numpy()
        episode, a = ix.anchors.sample(u[0])
        length = ix.episodes.length[episode]
        left, right = a, length - 1 - a  # room on each side of the anchor
        d = self.d_thresh
        if self.neg_radius is not None:
            left_pos, right_pos = np.minimum(d, left), np.minimum(d, right)
        elif self.same_side:  # a negative must fit beyond the positive on its side
            left_pos, right_pos = np.clip(left - 1, 0, d), np.clip(right - 1, 0, d)
        else:  # a negative must fit beyond the positive on either side
            room = np.maximum(left, right) - 1
            left_pos, right_pos = np.minimum(np.minimum(d, left), room), np.minimum(np.minimum(d, right), room)
        p, _ = draw_from_segments(a - left_pos, left_pos, a + 1, right_pos, u[1])
        dist = np.abs(p - a) if self.neg_radius is None else self.neg_radius
        below, above = np.maximum(a - dist, 0), np.maximum(length - 1 - a - dist, 0)
        if self.same_side:
            on_left = p < a
            below, above = np.where(on_left, below, 0), np.where(on_left, 0, above)
        n, _ = draw_from_segments(0, below, a + dist + 1, above, u[2])
        base = ix.episodes.start[episode]
        index = np.stack([base + a, base + p, base + n], -1)
        return torch.from_numpy(index), {
            "positive_offset": torch.from_numpy(p - a),
            "negative_offset": torch.from_numpy(n - a),
        }
