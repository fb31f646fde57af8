"""The lookup structure of a :class:`~vep_torchrl.data.value_index.ValueIndex`: each task's
sorted distinct values, cut into bins, as two tables, and the exact searches over them.

Why a lookup table and not ``torch.searchsorted`` alone: a binary search over millions of
keys costs a cache miss per level, about 0.5 us per query here, which caps a triplet
sampler near 0.3M triplets/s. The table cuts each task's value range into equal-width bins
(linear, or linear in the float32 bit pattern for sparse-reward values ``gamma**k``, which
crowd towards 0) and records for every bin its first sorted position and, when the bin
holds a single distinct value, that value. Two uses:

- **Exact edges** (:meth:`ValueTable.first_at_least`, :meth:`ValueTable.edge_bounds`): a
  query reads one table entry and compares against the handful of distinct values in its
  bin; bins holding more distinct values than the scan width fall back to ``searchsorted``
  over the distinct values, for the queries that land in them only.
- **Draws** (:attr:`ValueTable.draw_table`, read by :mod:`vep_torchrl.data.value_draws`):
  the edge bins of a window give, with one table read per edge, a range of sorted positions
  that is exact unless the bin holds several distinct values, and then only one bin too
  wide.

Keys are ``(task << 32) | bits(value)`` (:func:`float_bits`): for non-negative float32
values the IEEE bit pattern orders like the value.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["LinearBins", "LogBins", "ValueTable", "float_bits"]

_SCAN = 16  # distinct values a crowded bin's queries compare against before a binary search
_MAX_OCCUPANCY = 1 << 22  # -occupancy up to this stays a NaN bit pattern (float32)


def float_bits(x: torch.Tensor) -> torch.Tensor:
    """int64 keys ordering like the non-negative float32 values ``x`` (negatives -> 0)."""
    return x.float().clamp_min(0.0).contiguous().view(torch.int32).long()


class LinearBins:
    """``x -> 1 + floor(x * scale)``, clipped: equal-width bins over ``(0, top]``; bin 0 is
    for ``x <= 0``. The same monotone float32 map for stored values and queries: a value in
    a lower bin than a query is smaller than it, one in a higher bin is larger."""

    kind = "linear"

    def __init__(self, top: float, size: int):
        self.size = size
        self._scale = np.float32((size - 1) / top)
        #: each bin's share of the query range (0, top]
        self.widths = np.concatenate([[0.0], np.full(size - 1, 1.0 / (size - 1))])

    def __call__(self, x: np.ndarray) -> np.ndarray:
        b = x * self._scale
        b += np.float32(1.0)
        return np.minimum(np.maximum(b, 0, out=b), self.size - 1, out=b).astype(np.int64)


class LogBins:
    """Bins on the float32 bit pattern (piecewise-linear in log2) over ``[low, top]``, the
    stored values' range, as fine as ``size`` allows; bin 0 holds queries ``x < low``."""

    kind = "log2"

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


class ValueTable:
    """The distinct values of sorted ``(task, value)`` keys and their bin tables.

    Args:
        keys: ``[M]`` sorted int64 keys ``(task << 32) | float_bits(value)``.
        num_tasks: number of tasks (bins are laid out per task).
        max_table_size: upper bound on the exact table's length (int64 entries).
        draw_table_size: upper bound on the draw table's length (16-byte entries, two per
            bin), as far as 64 bins per task allow.

    Attributes:
        dkeys: ``[D]`` the distinct keys; ``dstart``: ``[D + 1]`` the first sorted position
            of each (and ``M``); ``dvalue``: ``[D]`` their float32 values.
        binning, crowded_share: the exact table's bin map (``"linear"`` or ``"log2"``) and
            the share of the query range falling into its bins with several distinct values.
        draw_map, draw_table, draw_crowded: the draw table's bin map, the table (per task
            and bin, copy 0 then copy 1: int32 ``(start, single value bits, stop, 0)`` as one
            complex128) and whether any of its bins holds several distinct values.
    """

    def __init__(self, keys: torch.Tensor, num_tasks: int, max_table_size: int, draw_table_size: int):
        self.num_tasks = num_tasks
        # Distinct (task, value) keys, and the first sorted position of each.
        dkeys, counts = torch.unique_consecutive(keys, return_counts=True)
        self.dkeys = dkeys.numpy()
        self.dstart = np.concatenate([[0], counts.cumsum(0).numpy()])
        # distinct values, padded for the exact path's scans (dvalue: a view without the pad)
        self._dvalue_padded = np.full(dkeys.numel() + _SCAN, np.inf, dtype=np.float32)
        self._dvalue_padded[: dkeys.numel()] = (dkeys & 0xFFFFFFFF).to(torch.int32).view(torch.float32).numpy()
        self.dvalue = self._dvalue_padded[: dkeys.numel()]
        busiest = int(np.bincount(self.dkeys >> 32).max()) if self.dkeys.size else 1
        # Enough bins to separate distinct values, few enough to stay in a core's cache
        # (a table lookup per query is the whole cost), as far as max_table_size allows.
        per_task = max(num_tasks, 1)
        wanted = 1 << math.ceil(math.log2(8 * busiest))
        budget = max(64, min(wanted, max_table_size // per_task))
        self.crowded_share, self._bin_map, first, occupancy = self._bins(budget)
        self.binning = self._bin_map.kind
        # Exact table. A bin with one distinct value answers "first >= x" with one
        # comparison; an empty bin needs none (+inf). Each bin is one int64 (first distinct
        # index, float32 bits of the single value): one cache line per query. A crowded bin
        # stores -occupancy instead, a NaN pattern: its queries compare against up to _SCAN
        # distinct values, and binary-search where even that is not enough.
        high = self._single_bits(first, occupancy)
        crowded = occupancy > 1
        high[crowded] = -np.minimum(occupancy[crowded], _MAX_OCCUPANCY)
        self._crowded = bool(crowded.any())
        self._scan = np.arange(min(int(occupancy.max(initial=0)), _SCAN))
        self._bins_table = (first[:-1].astype(np.int64) & 0xFFFFFFFF) | (high.astype(np.int64) << 32)
        # Draw table: per bin its range of sorted *positions* and its single value, 16 bytes
        # read at once. Draws tolerate crowded bins (their frames are checked), so this
        # table can be coarser than the exact one, to stay in cache. It comes twice: a
        # crowded bin holds +inf in the first copy (an edge there stays at the bin's start)
        # and -inf in the second (the edge moves to the bin's stop); a query reads the copy
        # that makes its range a superset of its bucket.
        draw_budget = max(64, min(wanted, draw_table_size // (2 * per_task)))
        if draw_budget < budget:
            _, self.draw_map, first, occupancy = self._bins(draw_budget)
        else:
            self.draw_map = self._bin_map
        crowded = occupancy > 1
        self.draw_crowded = bool(crowded.any())
        table = np.zeros((2, occupancy.size, 4), dtype=np.int32)
        table[:, :, 0] = self.dstart[first[:-1]]
        table[:, :, 1] = self._single_bits(first, occupancy)
        table[1, crowded, 1] = np.float32(-np.inf).view(np.int32)
        table[:, :, 2] = self.dstart[first[1:]]
        self.draw_table = table.view(np.complex128).reshape(-1)  # one 16-byte item per bin

    def _bins(self, budget: int):
        """The bin map, of about ``budget`` bins per task, whose crowded bins cover the
        least of the query range, with each bin's first distinct index and occupancy."""
        dtask = self.dkeys >> 32
        low, top = (float(self.dvalue.min()), float(self.dvalue.max())) if dtask.size else (1.0, 1.0)
        # Two bin maps: linear suits values spread evenly, logarithmic (float32 bits) suits
        # sparse-reward values gamma**k, which crowd towards 0.
        best = None
        for bin_map in (LinearBins(top, budget), LogBins(low, top, budget)):
            code = dtask * bin_map.size + bin_map(self.dvalue)
            first = np.searchsorted(code, np.arange(self.num_tasks * bin_map.size + 1, dtype=np.int64))
            occupancy = first[1:] - first[:-1]
            crowded = occupancy > 1
            share = float(np.tile(bin_map.widths, self.num_tasks)[crowded].sum()) / max(self.num_tasks, 1)
            if best is None or share < best[0]:
                best = (share, bin_map, first, occupancy)
        return best

    def _single_bits(self, first: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
        """int32 bits per bin: its one distinct value, +inf when empty (crowded: +inf too)."""
        high = np.full(occupancy.size, np.inf, dtype=np.float32).view(np.int32)
        one = occupancy == 1
        high[one] = self.dvalue[first[:-1][one]].view(np.int32)
        return high

    @property
    def nbytes(self) -> int:
        """Memory held by the tables and the distinct values, in bytes."""
        arrays = (self.dkeys, self.dstart, self._dvalue_padded, self._bins_table, self.draw_table)
        return sum(a.nbytes for a in arrays)

    # -- exact edges ---------------------------------------------------------------------
    def first_at_least(self, task: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Sorted position of the first frame of ``task`` with ``value >= x`` (exact), on
        numpy arrays (int64 ``task`` and float32 ``x``, broadcasting together)."""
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
        return self.dstart.take(distinct)

    def _crowded_lookup(self, task: np.ndarray, x: np.ndarray, first: np.ndarray, occupancy: np.ndarray) -> np.ndarray:
        """First distinct index >= x for queries in bins holding several distinct values."""
        scan = first[:, None] + self._scan
        below = (self._dvalue_padded.take(scan) < x[:, None]) & (self._scan < occupancy[:, None])
        distinct = first + below.sum(1)
        deep = occupancy > self._scan.size
        if deep.any():
            bits = x[deep].view(np.int32).astype(np.int64)
            distinct[deep] = np.searchsorted(self.dkeys, (task[deep] << 32) | np.maximum(bits, 0))
        return distinct

    def edge_bounds(self, task: np.ndarray, lo: np.ndarray, stop_edge: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sorted positions ``[start, stop)`` of the frames of ``task`` with
        ``lo <= value < stop_edge`` (flat arrays; ``stop >= start``)."""
        both = self.first_at_least(np.concatenate([task, task]), np.concatenate([lo, stop_edge]))
        start, stop = both[: task.size], both[task.size :]
        return start, np.maximum(stop, start)

    def search(self, task: np.ndarray, x: np.ndarray) -> np.ndarray:
        """:meth:`first_at_least` by binary search over the distinct keys (flat arrays)."""
        key = x.view(np.int32).astype(np.int64)
        np.maximum(key, 0, out=key)  # negative x: the task's first value
        key |= task << 32
        return self.dstart.take(np.searchsorted(self.dkeys, key))
