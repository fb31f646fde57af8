"""Per-task sorted Monte Carlo values (Algorithm 1, lines 3-4).

The paper keeps, for every task, "a dictionary mapping sorted value estimates to frame
indices" and queries it by binary search. :class:`ValueIndex` is that index as flat
tensors and answers a whole batch of range queries at once.

Frames with value 0 (after an episode's last reward) are left out (line 3). Frames are
sorted by ``(task, value)``; for non-negative float32 values the IEEE bit pattern orders
like the value, so the int64 key ``(task << 32) | bits(value)`` sorts all tasks in one go
with no floating-point offset between them.

Why a lookup table and not ``torch.searchsorted`` alone: a binary search over millions of
keys costs a cache miss per level, about 0.5 us per query here, which caps a triplet
sampler near 0.3M triplets/s. Sparse-reward values are few and discrete (``gamma**k``), so
the index keeps the *distinct* values of each task, cuts each task's value range into
equal-width bins, and records for every bin the first distinct value inside it. A query
then reads one table entry and compares against the handful of distinct values in its bin:
a fixed number of small tensor operations, exact, whatever the number of frames. Bins that
hold more distinct values than the scan width fall back to ``searchsorted`` over the
distinct values, for the queries that land in them only.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDictBase

from .schema import TASK, VALUE
from .segments import draw_from_segments

__all__ = ["ValueIndex"]

_SCAN = 16  # distinct values a crowded bin's queries compare against before a binary search

def _float_bits(x: torch.Tensor) -> torch.Tensor:
    """int64 keys ordering like the non-negative float32 values ``x`` (negatives -> 0)."""
    return x.float().clamp_min(0.0).contiguous().view(torch.int32).long()


class _LinearBins:
    """``x -> 1 + floor(x * scale)``, clipped: equal-width bins over ``(0, top]``; bin 0 is
    for ``x <= 0``. The same monotone float32 map for stored values and queries: a value in
    a lower bin than a query is smaller than it, one in a higher bin is larger."""

    def __init__(self, top: float, size: int):
        self.size = size
        self._scale = np.float32((size - 1) / top)
        #: each bin's share of the query range (0, top]
        self.widths = np.concatenate([[0.0], np.full(size - 1, 1.0 / (size - 1))])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        b = x * self._scale
        b += np.float32(1.0)
        return np.minimum(np.maximum(b, 0, out=b), self.size - 1, out=b).astype(np.int64)


class _LogBins:
    """Bins on the float32 bit pattern (piecewise-linear in log2) over ``[low, top]``, the
    stored values' range, as fine as ``size`` allows; bin 0 holds queries ``x < low``."""

    def __init__(self, low: float, top: float, size: int):
        self._base = int(np.float32(low).view(np.int32))
        span = int(np.float32(top).view(np.int32)) - self._base
        self._shift = max(0, math.ceil(math.log2(max(span, 1) / max(size - 2, 1))))
        self._offset = self._base - (1 << self._shift)  # folds the "+ 1" of bin 0 in
        self.size = (span >> self._shift) + 2
        edges = (self._base + (np.arange(self.size - 1, dtype=np.int64) << self._shift)).astype(np.int32)
        lows = np.concatenate([[0.0], edges.view(np.float32).astype(np.float64)])
        highs = np.concatenate([lows[1:], [top]])
        self.widths = (np.clip(highs, 0, top) - np.clip(lows, 0, top)) / top

    def __call__(self, x: np.ndarray) -> np.ndarray:
        b = x.view(np.int32).astype(np.int64)  # int64: negative x must not wrap around
        b -= self._offset
        b >>= self._shift
        return np.minimum(np.maximum(b, 0, out=b), self.size - 1, out=b)


class ValueIndex:
    """Frames of each task sorted by value, for batched "value in [lo, hi]" queries.

    Args:
        values: ``[N]`` non-negative values, one per dataset frame.
        task: ``[N]`` task ids (default: one task).
        num_tasks: number of tasks (default: ``task.max() + 1``); tasks without valued
            frames are allowed here, the samplers decide whether that is an error.
        max_table_size: upper bound on the bin table's length (int64 entries, shared by
            all tasks); the default, ``2**22``, is 32 MiB.

    Attributes:
        index: ``[M]`` dataset indices of the valued frames, sorted by (task, value).
        values: ``[M]`` their values (float32, as stored).
        offsets: ``[num_tasks + 1]``; task ``t`` owns positions ``offsets[t]:offsets[t+1]``.

    Bounds are rounded to float32, the precision of the stored values, and then compared
    exactly: ``v`` is in ``[lo, hi]`` when ``float32(lo) <= v <= float32(hi)``.
    """

    def __init__(
        self,
        values: torch.Tensor,
        task: torch.Tensor | None = None,
        num_tasks: int | None = None,
        *,
        max_table_size: int = 2**22,
    ):
        values = torch.as_tensor(values).reshape(-1)
        if task is None:
            task = torch.zeros(values.shape, dtype=torch.long)
        task = torch.as_tensor(task).reshape(-1).long()
        if task.shape != values.shape:
            raise ValueError(f"values has {values.numel()} entries but task has {task.numel()}.")
        if values.is_floating_point() and not bool(torch.isfinite(values).all()):
            raise ValueError("values contain NaN or inf; recompute them with monte_carlo_values.")
        if bool((values < 0).any()):
            raise ValueError(
                f"values must be >= 0, found {int((values < 0).sum())} negative ones: they come "
                "from negative raw rewards; compute values with binarize=True."
            )
        if task.numel() and int(task.min()) < 0:
            raise ValueError("task ids must be >= 0.")
        inferred = int(task.max()) + 1 if task.numel() else 0
        self.num_tasks = inferred if num_tasks is None else int(num_tasks)
        if self.num_tasks < inferred:
            raise ValueError(f"task ids reach {inferred - 1} but num_tasks is {self.num_tasks}.")
        if max_table_size < max(self.num_tasks, 1):
            raise ValueError(f"max_table_size must be at least num_tasks ({self.num_tasks}).")
        keep = (values > 0).nonzero().squeeze(-1)
        keys, order = torch.sort((task[keep] << 32) | _float_bits(values[keep]))
        self.index = keep[order]
        self.values = values[self.index].float()
        self.offsets = torch.searchsorted(keys, torch.arange(self.num_tasks + 1, dtype=torch.long) << 32)
        # numpy views of the same memory for the hot path
        self._index, self._offsets, self._values = self.index.numpy(), self.offsets.numpy(), self.values.numpy()
        self._build_table(keys, max_table_size)

    def _build_table(self, keys: torch.Tensor, max_table_size: int) -> None:
        # Distinct (task, value) keys, and the first sorted position of each.
        dkeys, counts = torch.unique_consecutive(keys, return_counts=True)
        if dkeys.numel() >= 2**31:
            raise ValueError("ValueIndex supports fewer than 2**31 distinct values.")
        self._dkeys = dkeys.numpy()
        self._dstart = np.concatenate([[0], counts.cumsum(0).numpy()])
        self._dvalue = (dkeys & 0xFFFFFFFF).to(torch.int32).view(torch.float32).numpy()
        dtask = self._dkeys >> 32
        busiest = int(np.bincount(dtask).max()) if dtask.size else 1
        # Enough bins to separate distinct values, few enough to stay in a core's cache
        # (a table lookup per query is the whole cost), as far as max_table_size allows.
        budget = max(64, min(1 << math.ceil(math.log2(8 * busiest)), max_table_size // max(self.num_tasks, 1)))
        low, top = (float(self._dvalue.min()), float(self._dvalue.max())) if dtask.size else (1.0, 1.0)
        # Two bin maps: linear suits values spread evenly, logarithmic (float32 bits) suits
        # sparse-reward values gamma**k, which crowd towards 0. Keep the one whose crowded
        # bins cover less of the query range.
        best = None
        for bin_map in (_LinearBins(top, budget), _LogBins(low, top, budget)):
            code = dtask * bin_map.size + bin_map(self._dvalue)
            first = np.searchsorted(code, np.arange(self.num_tasks * bin_map.size + 1, dtype=np.int64))
            occupancy = first[1:] - first[:-1]
            crowded = occupancy > 1
            share = float(np.tile(bin_map.widths, self.num_tasks)[crowded].sum()) / max(self.num_tasks, 1)
            if best is None or share < best[0]:
                best = (share, bin_map, first, occupancy)
        self.crowded_share, self._bin_map, first, occupancy = best
        # A bin with one distinct value answers "first >= x" with one comparison; an empty
        # bin needs none (+inf). Each bin is one int64 (first distinct index, float32 bits of
        # the single value): one cache line per query. A crowded bin stores -occupancy
        # instead, a NaN pattern: its queries compare against up to _SCAN distinct values,
        # and binary-search where even that is not enough.
        high = np.full(occupancy.size, np.inf, dtype=np.float32).view(np.int32)
        one = occupancy == 1
        high[one] = self._dvalue[first[:-1][one]].view(np.int32)
        crowded = occupancy > 1
        high[crowded] = -occupancy[crowded]
        self._crowded = bool(crowded.any())
        self._scan = np.arange(min(int(occupancy.max(initial=0)), _SCAN))
        self._dvalue_padded = np.concatenate([self._dvalue, np.full(_SCAN, np.inf, dtype=np.float32)])
        self._bins_table = (first[:-1].astype(np.int64) & 0xFFFFFFFF) | (high.astype(np.int64) << 32)

    def first_at_least(self, task: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Sorted position of the first frame of ``task`` with ``value >= x``.

        The hot path of every value sampler, on numpy arrays (int64 ``task`` and float32
        ``x``, broadcasting together) because at a few thousand queries the per-operation
        cost of torch dominates: callers batch their queries into one call.
        """
        code = task * self._bin_map.size + self._bin_map(x)
        pair = self._bins_table.take(code).view(np.int32)  # (first, single bits) little-endian
        single = pair[..., 1::2].view(np.float32)
        distinct = pair[..., 0::2] + (single < x)
        if self._crowded:
            crowded = np.isnan(single)
            if crowded.any():
                distinct[crowded] = self._crowded_lookup(
                    np.broadcast_to(task, code.shape)[crowded],
                    np.broadcast_to(x, code.shape)[crowded],
                    pair[..., 0::2][crowded].astype(np.int64),
                    -pair[..., 1::2][crowded].astype(np.int64),
                )
        return self._dstart.take(distinct)

    def _crowded_lookup(self, task: np.ndarray, x: np.ndarray, first: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
        """First distinct index >= x for queries in bins holding several distinct values."""
        scan = first[:, None] + self._scan
        below = (self._dvalue_padded.take(scan) < x[:, None]) & (self._scan < occupancy[:, None])
        distinct = first + below.sum(1)
        deep = occupancy > self._scan.size
        if deep.any():
            bits = x[deep].view(np.int32).astype(np.int64)
            distinct[deep] = np.searchsorted(self._dkeys, (task[deep] << 32) | np.maximum(bits, 0))
        return distinct

    @classmethod
    def from_tensordict(
        cls,
        data: TensorDictBase,
        value_key=VALUE,
        task_key=TASK,
        num_tasks: int | None = None,
    ) -> ValueIndex:
        keys = data.keys(include_nested=True)
        if value_key not in keys:
            raise KeyError(
                f"the data has no {value_key!r}: add Monte Carlo values first "
                "(OfflineDataset.add_values(gamma=...) or the MonteCarloValue transform)."
            )
        task = data.get(task_key) if task_key in keys else None
        return cls(data.get(value_key), task, num_tasks=num_tasks)

    def __len__(self) -> int:
        return self.index.numel()

    @property
    def sizes(self) -> torch.Tensor:
        """``[num_tasks]`` number of valued frames of each task."""
        return self.offsets[1:] - self.offsets[:-1]

    @property
    def num_distinct(self) -> torch.Tensor:
        """``[num_tasks]`` number of distinct values of each task."""
        return torch.from_numpy(np.bincount(self._dkeys >> 32, minlength=self.num_tasks))

    def distinct_values(self, task: int) -> torch.Tensor:
        """The sorted distinct values of a task (float64)."""
        lo, hi = np.searchsorted(self._dkeys, np.array([task, task + 1], dtype=np.int64) << 32)
        return torch.from_numpy(self._dvalue[lo:hi].astype(np.float64))

    def value_range(self, task: int) -> tuple[float, float]:
        """Smallest and largest value of a task (raises if it has no valued frame)."""
        lo, hi = int(self.offsets[task]), int(self.offsets[task + 1])
        if lo == hi:
            raise ValueError(f"task {task} has no frame with a non-zero value.")
        return float(self.values[lo]), float(self.values[hi - 1])

    def bounds(self, task: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sorted positions ``[start, stop)`` of the frames of ``task`` with ``lo <= value <= hi``.

        All arguments broadcast to one batch shape; ``lo > hi`` is an empty range.
        """
        task, lo, hi = torch.broadcast_tensors(
            torch.as_tensor(task).long(), torch.as_tensor(lo).float(), torch.as_tensor(hi).float()
        )
        if task.numel() and (int(task.min()) < 0 or int(task.max()) >= self.num_tasks):
            raise ValueError(f"task ids must lie in 0..{self.num_tasks - 1}.")
        flat = [t.reshape(-1).numpy() for t in (task, lo, hi)]
        start, stop = self._bounds(*flat)
        return torch.from_numpy(start).view(task.shape), torch.from_numpy(stop).view(task.shape)

    def _bounds(self, task: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`bounds` on flat numpy arrays: int64 ``task``, float32 ``lo`` and ``hi``."""
        # value <= hi  <=>  not (value >= nextafter(hi)): both ends become "first at least".
        edges = np.concatenate([lo, np.nextafter(hi, np.float32(np.inf))])
        both = self.first_at_least(np.concatenate([task, task]), edges)
        start, stop = both[: task.size], both[task.size :]
        return start, np.maximum(stop, start)

    def count(self, task: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
        """Number of frames of ``task`` with ``lo <= value <= hi``, for each query."""
        start, stop = self.bounds(task, lo, hi)
        return stop - start

    def sample(
        self,
        task: torch.Tensor,
        lo: torch.Tensor,
        hi: torch.Tensor,
        *,
        outside: bool = False,
        generator: torch.Generator | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw one frame per query, uniformly among the frames of ``task`` whose value
        lies in ``[lo, hi]`` (or, with ``outside=True``, outside it: ``< lo`` or ``> hi``).

        Returns:
            ``(index, found)``: dataset indices, and ``False`` where no frame qualifies
            (those entries of ``index`` are -1).
        """
        start, stop = self.bounds(task, lo, hi)
        shape = start.shape
        task = torch.as_tensor(task).long().expand(shape).reshape(-1).numpy()
        u = torch.rand(shape, dtype=torch.float64, generator=generator).reshape(-1).numpy()
        start, stop = start.reshape(-1).numpy(), stop.reshape(-1).numpy()
        if outside:
            first, last = self._offsets.take(task), self._offsets.take(task + 1)
            pos, found = draw_from_segments(first, start - first, stop, last - stop, u)
        else:
            pos, found = draw_from_segments(start, stop - start, stop, 0, u)
        return torch.from_numpy(self.gather(pos, found)).view(shape), torch.from_numpy(found).view(shape)

    def gather(self, position: np.ndarray, found: np.ndarray) -> np.ndarray:
        """Dataset indices at sorted ``position`` where ``found``, -1 elsewhere."""
        if not len(self):
            return np.full(position.shape, -1, dtype=np.int64)
        return np.where(found, self._index.take(np.where(found, position, 0)), -1)
