"""Sets of g values as sorted unions of closed intervals, and uniform draws from them.

The value-triplet sampler redraws g when a bucket is empty. Redrawing g ~ U(0, 1] until
the anchor, positive and negative buckets of tasks (i, j, k) are all non-empty makes g
uniform over the *feasible set* of that task triple. Here that set is computed once, as
intervals, so a failed draw is replaced by one exact draw from it instead of a loop.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["IntervalTable", "clip_intervals", "cover", "intersect"]


def clip_intervals(iv: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    """Intervals ``[K, 2]`` clipped to ``[lo, hi]``, empty ones dropped."""
    iv = iv.clamp(lo, hi)
    return iv[iv[:, 1] > iv[:, 0]]


def cover(points: torch.Tensor, radius: float) -> torch.Tensor:
    """The union of ``[p - radius, p + radius]`` over sorted ``points``, as disjoint intervals."""
    if points.numel() == 0:
        return torch.zeros(0, 2, dtype=torch.float64)
    points = points.double()
    breaks = (points[1:] - points[:-1]) > 2 * radius
    first = torch.cat([torch.ones(1, dtype=torch.bool), breaks])
    last = torch.cat([breaks, torch.ones(1, dtype=torch.bool)])
    return torch.stack([points[first] - radius, points[last] + radius], -1)


def intersect(*sets: torch.Tensor) -> torch.Tensor:
    """Intersection of unions of disjoint intervals (each ``[K, 2]``), as disjoint intervals."""
    edges = torch.cat([s.reshape(-1) for s in sets])
    step = torch.cat([torch.tensor([1, -1]).repeat(s.shape[0]) for s in sets])
    order = torch.argsort(edges, stable=True)
    edges, depth = edges[order], step[order].cumsum(0)
    inside = (depth[:-1] == len(sets)).nonzero().squeeze(-1)
    out = torch.stack([edges[inside], edges[inside + 1]], -1)
    return out[out[:, 1] > out[:, 0]]


class IntervalTable:
    """Many interval sets, one per integer code, with batched uniform draws from each.

    Args:
        sets: ``sets[c]`` is a ``[K_c, 2]`` tensor of disjoint sorted intervals.
    """

    def __init__(self, sets: list[torch.Tensor]):
        counts = np.array([s.shape[0] for s in sets], dtype=np.int64)
        flat = torch.cat(sets).double().numpy() if sets else np.zeros((0, 2))
        self._lo = flat[:, 0]
        self._length = flat[:, 1] - flat[:, 0]
        self._end = np.cumsum(self._length)
        self._first = np.concatenate([[0], np.cumsum(counts)])
        start = np.concatenate([[0.0], self._end])
        self._start = start[:-1]
        self._base = start[self._first[:-1]]
        #: total length of each set (the probability that g ~ U(0, 1] lands in it)
        self.measure = start[self._first[1:]] - self._base

    def sample(self, code: np.ndarray, u: np.ndarray) -> np.ndarray:
        """One point per ``code``, uniform over its set, from float64 uniforms ``u``."""
        target = self._base[code] + u * self.measure[code]
        k = np.searchsorted(self._end, target, side="right")
        k = np.clip(k, self._first[code], self._first[code + 1] - 1)
        return self._lo[k] + np.clip(target - self._start[k], 0.0, self._length[k])
