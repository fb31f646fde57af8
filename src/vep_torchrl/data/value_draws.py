"""Batched uniform draws of frames by value window, the kernels behind the ``draw_*``
methods of :class:`~vep_torchrl.data.value_index.ValueIndex`.

The edge bins of a window give, with one read of the draw table
(:class:`~vep_torchrl.data.value_table.ValueTable`) per edge, a range of sorted positions
that is exact unless the bin holds several distinct values, and then only one bin too wide.
A frame is drawn uniformly from that range and kept if its value lies in the window; the
rare miss (a frame of a crowded edge bin) is redrawn from the exact range with a fresh
uniform. Drawing from a superset ``S`` of the window ``W`` and, on a miss, uniformly from
``W`` gives every frame of ``W`` probability ``1/|S| + (1 - |W|/|S|) / |W| = 1/|W|``: the
draw is exactly uniform. Index and value of every frame are packed in one int64, so a draw
costs one table read per edge and one read of the frame, whatever the number of frames or
distinct values. (Memory: 8 more bytes per valued frame than the index and values alone,
and a 4 MiB table.)
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .segments import draw_from_segments
from .value_table import ValueTable

__all__ = ["ValueDraw", "WindowDraws", "draw_in_range"]

# which copy of the draw table each edge (start, stop) of a bucket reads: within a window,
# beyond it, and for a triplet's rows (anchor and positive within, negative beyond)
_WITHIN_COPY = np.array([0, 1])
_BEYOND_COPY = np.array([1, 0])
_TRIPLET_COPY = np.array([[0, 0, 1], [1, 1, 0]])


class ValueDraw(NamedTuple):
    """One drawn frame per query (numpy arrays of the batch shape)."""

    #: int64 dataset indices; -1 where ``found`` is False
    index: np.ndarray
    #: float32 values of those frames; 0 where ``found`` is False
    value: np.ndarray
    #: False where no frame qualifies
    found: np.ndarray


def draw_in_range(start: np.ndarray, stop: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions drawn uniformly from ``[start, stop)`` (float64 ``u`` in [0, 1)), and
    whether the range is non-empty; an empty range gives ``start - 1``, as in
    :func:`~vep_torchrl.data.segments.draw_from_segments`."""
    count = stop - start
    k = (u * count).astype(np.int64)
    np.minimum(k, count - 1, out=k)  # u < 1, but u * count can round up to count
    k += start
    return k, count > 0


class WindowDraws:
    """Draws over the valued frames sorted by ``(task, value)``.

    Args:
        table: the lookup structure of those frames' keys.
        index: ``[M]`` int64 dataset indices of the sorted frames.
        values: ``[M]`` their float32 values.
        offsets: ``[num_tasks + 1]`` int64; task ``t`` owns ``offsets[t]:offsets[t+1]``.
    """

    def __init__(self, table: ValueTable, index: np.ndarray, values: np.ndarray, offsets: np.ndarray):
        self._table = table
        self._offsets = offsets
        self._ends = offsets[1:]  # _ends[t]: one past task t's last position
        self._task_size = np.diff(offsets)
        # each valued frame as one int64: dataset index (low half), value bits (high half)
        self._frames = np.empty(index.size, dtype=np.int64)
        np.bitwise_or(index, values.view(np.int32).astype(np.int64) << 32, out=self._frames)
        self._draw_map, self._draw_table = table.draw_map, table.draw_table
        self._draw_crowded = table.draw_crowded
        upper = self._draw_table.size // 2  # where the second copy starts
        self._copy_offset = {
            "within": _WITHIN_COPY * upper,
            "beyond": _BEYOND_COPY * upper,
            "triplet": _TRIPLET_COPY * upper,
        }

    @property
    def nbytes(self) -> int:
        """Memory held by the packed frames, in bytes (the tables count in the table's)."""
        return self._frames.nbytes

    def at(self, position: np.ndarray, found: np.ndarray) -> ValueDraw:
        """The frames at sorted ``position`` (>= -1) where ``found``."""
        if not self._frames.size:
            return ValueDraw(np.full(found.shape, -1, dtype=np.int64), np.zeros(found.shape, np.float32), found & False)
        frame = self._frames.take(position).view(np.uint32).reshape((*position.shape, 2))
        index = np.where(found, frame[..., 0], np.int64(-1))
        value = np.where(found, frame[..., 1].view(np.float32), np.float32(0.0))
        return ValueDraw(index, value, found)

    def draw(self, task, edges, roles: str, u, generator) -> ValueDraw:
        """Per query a frame of ``task`` drawn uniformly with ``edges[0] <= v < edges[1]``
        (``roles="within"``), outside that (``"beyond"``), or the first two rows of axis 0
        within and the third beyond (``"triplet"``).

        ``edges`` is ``[2, ...]`` float32, broadcasting (right-aligned) with ``task`` and the
        uniforms ``u``: their bins are computed once for all the queries that share them
        (the three roles of a triplet share ``g``).
        """
        if not self._frames.size:
            shape = np.broadcast_shapes(task.shape, edges.shape[1:], np.shape(u))
            return ValueDraw(np.full(shape, -1, dtype=np.int64), np.zeros(shape, np.float32), np.zeros(shape, bool))
        copy = self._copy_offset.get((roles, edges.ndim))
        if copy is None:
            copy = self._copy_offset[roles]
            copy = self._copy_offset[roles, edges.ndim] = copy.reshape(copy.shape + (1,) * (edges.ndim - copy.ndim))
        code = self._draw_map(edges) + (task * self._draw_map.size + copy)  # [2, ...]
        entry = self._draw_table.take(code).view(np.int32).reshape((*code.shape, 4))
        # past the bin where its one value is below the edge (a crowded bin: the copy's +-inf)
        past = entry[..., 1].view(np.float32) < edges
        start, stop = np.where(past, entry[..., 2], entry[..., 0])
        if roles == "within":
            position, nonempty = draw_in_range(start, stop, u)
        elif roles == "beyond":
            position, nonempty = self._draw_outside(task, start, stop, u)
        else:
            position, nonempty = self._draw_triplet_ranges(task, start, stop, u)
        frame = self._frames.take(position).view(np.uint32).reshape((*position.shape, 2))
        value = frame[..., 1].view(np.float32)
        retry = None
        if not self._draw_crowded:  # every range was exact
            found = nonempty
        else:  # a range may hold frames of crowded edge bins outside the bucket
            ok = (value >= edges[0]) & (value < edges[1])
            if roles == "beyond":
                np.logical_not(ok, out=ok)
            elif roles == "triplet":
                np.logical_not(ok[2:], out=ok[2:])
            found = ok & nonempty
            retry = nonempty > ok
        out = ValueDraw(np.where(found, frame[..., 0], np.int64(-1)), np.where(found, value, np.float32(0.0)), found)
        if retry is not None and retry.any():
            self._redraw(retry, task, edges, roles, generator, out)
        return out

    def _draw_triplet_ranges(self, task, start, stop, u) -> tuple[np.ndarray, np.ndarray]:
        """Positions ``[3, ...]``: rows 0 and 1 from ``[start, stop)``, row 2 from
        ``[first, start) U [stop, end)`` of its task, in few array operations (the hot path
        of the triplet sampler). Row 2 counts its two ranges as one, going round the task:
        ``stop, ..., end - 1, first, ..., start - 1``."""
        count = stop - start
        inner = np.maximum(count[2:], 0)  # both edges in one crowded bin: no inner range
        size, end = self._task_size.take(task[2:]), self._ends.take(task[2:])
        np.subtract(size, inner, out=count[2:])
        k = (u * count).astype(np.int64)
        np.minimum(k, count - 1, out=k)  # u < 1, but u * count can round up to count
        position = k + start
        row = position[2:]
        row += inner  # from max(stop, start) on
        row -= (row >= end) * size  # past the task's end: continue at its first frame
        return position, count > 0

    def _draw_outside(self, task, start, stop, u) -> tuple[np.ndarray, np.ndarray]:
        """Positions drawn from ``[first, start) U [stop, end)`` of each task."""
        first, end = self._offsets.take(task), self._ends.take(task)
        stop = np.maximum(stop, start)  # both edges in one crowded bin: no inner range
        return draw_from_segments(first, start - first, stop, end - stop, u)

    def _redraw(self, retry, task, edges, roles: str, generator, out: ValueDraw) -> None:
        """Redraw ``out`` where ``retry`` from the exact ranges, one fresh uniform each."""
        shape = retry.shape
        rows = np.unravel_index(np.flatnonzero(retry), shape)

        def pick(a):
            return a[rows] if a.shape == shape else np.broadcast_to(a, shape)[rows]

        task = pick(task)
        start = self._table.search(task, pick(edges[0]))
        stop = np.maximum(self._table.search(task, pick(edges[1])), start)
        u = torch.rand(task.shape, dtype=torch.float64, generator=generator).numpy()
        beyond = rows[0] == 2 if roles == "triplet" else roles == "beyond"
        first, end = self._offsets.take(task), self._ends.take(task)
        draw = self.at(
            *draw_from_segments(
                np.where(beyond, first, start),
                np.where(beyond, start - first, stop - start),
                stop,
                np.where(beyond, end - stop, 0),
                u,
            )
        )
        for full, part in zip(out, draw, strict=True):
            full[rows] = part
