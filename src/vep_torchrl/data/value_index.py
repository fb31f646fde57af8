"""Per-task sorted Monte Carlo values and the value-matched draws of VEP (paper Sec. IV-B,
Algorithm 1).

The paper keeps, for every task, "a dictionary mapping sorted value estimates to frame
indices" and queries it by binary search. :class:`ValueIndex` is that index as flat arrays,
and it answers whole batches at once: range counts, and the draws a sampler needs, named
after the paper: anchors and positives within ``v_thresh`` of a target value ``g``
(:meth:`~ValueIndex.draw_within`), negatives beyond it (:meth:`~ValueIndex.draw_beyond`),
both roles of a triplet in one call (:meth:`~ValueIndex.draw_triplets`), and the authors'
temporal variant's uniform and nearest-value anchors (:meth:`~ValueIndex.draw_valued`,
:meth:`~ValueIndex.draw_nearest`). The samplers use these methods only.

Frames with value 0 (after an episode's last reward) are left out (Algorithm 1, "remove
the frames whose value is 0"). Frames are sorted by ``(task, value)``; for non-negative
float32 values the IEEE bit pattern orders like the value, so the int64 key
``(task << 32) | bits(value)`` sorts all tasks in one go with no floating-point offset
between them.

This module holds the index's construction, its queries and the draws' arguments; the
lookup tables that make a query or a draw cost one table read per edge are in
:mod:`vep_torchrl.data.value_table`, and the draw kernels (exactly uniform, whatever the
number of frames or distinct values) in :mod:`vep_torchrl.data.value_draws`.

The hot-path methods take and return numpy arrays (the samplers' index arithmetic runs in
numpy, see :mod:`vep_torchrl.data.segments`); every uniform comes from a torch generator.
"""

from __future__ import annotations

import functools

import numpy as np
import torch
from tensordict import TensorDictBase

from .schema import TASK, VALUE
from .value_draws import ValueDraw, WindowDraws, draw_in_range
from .value_table import ValueTable, float_bits

__all__ = ["ValueDraw", "ValueIndex"]

_INF = np.float32(np.inf)


@functools.lru_cache(maxsize=64)
def _plus_minus(v_thresh: float, ndim: int) -> np.ndarray:
    """``[[-v], [+v]]`` in float32, shaped to broadcast against ``ndim``-dimensional ``g``."""
    out = np.array([-v_thresh, v_thresh], dtype=np.float32).reshape((2,) + (1,) * ndim)
    out.flags.writeable = False
    return out


def _one(draw: ValueDraw) -> ValueDraw:
    """A batch of one draw as 0-d arrays."""
    return ValueDraw(*(x.reshape(()) for x in draw))


def _int64(x) -> np.ndarray:
    return np.asarray(x, dtype=np.int64)


def _float32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


class ValueIndex:
    """Frames of each task sorted by value, for batched value-window queries and draws.

    Args:
        values: ``[N]`` non-negative values, one per dataset frame.
        task: ``[N]`` task ids (default: one task).
        num_tasks: number of tasks (default: ``task.max() + 1``); tasks without valued
            frames are allowed here, the samplers decide whether that is an error.
        max_table_size: upper bound on the exact bin table's length (int64 entries, shared
            by all tasks); the default, ``2**22``, is 32 MiB.
        draw_table_size: upper bound on the draw table's length (16-byte entries, two per
            bin, shared by all tasks), as far as 64 bins per task allow; the default,
            ``2**18``, is 4 MiB, small enough to stay in a core's cache.

    Attributes:
        index: ``[M]`` dataset indices of the valued frames, sorted by (task, value).
        values: ``[M]`` their values (float32, as stored).
        offsets: ``[num_tasks + 1]``; task ``t`` owns positions ``offsets[t]:offsets[t+1]``.
        binning: ``"linear"`` or ``"log2"``, the bin map chosen for these values.
        crowded_share: share of the query range falling into bins with several distinct
            values (0 for ``gamma**k`` values with log2 bins).

    Bounds are rounded to float32, the precision of the stored values, and then compared
    exactly: ``v`` is in ``[lo, hi]`` when ``float32(lo) <= v <= float32(hi)``; the window
    of a target ``g`` is ``[g - v_thresh, g + v_thresh]`` computed in float32
    (:meth:`window`).

    The ``draw_*`` methods are the samplers' hot path: numpy arrays in and out, task ids
    not checked (pass ids in ``0..num_tasks-1``), uniforms ``u`` in ``[0, 1)`` (float64,
    from the caller's torch generator) or, when ``u`` is None, drawn from ``generator``; a
    draw that needs an exact second try takes one more uniform from ``generator``, so a
    seeded generator reproduces every draw. :meth:`bounds`, :meth:`count` and
    :meth:`sample` are the same queries on torch tensors, with checks.

    Examples:
        >>> import numpy as np
        >>> import torch
        >>> from vep_torchrl import ValueIndex
        >>> values = torch.tensor([0.0, 0.5, 0.25, 1.0, 0.0, 0.75, 0.875, 1.0])
        >>> task = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1])
        >>> index = ValueIndex(values, task)
        >>> len(index), index.sizes.tolist()  # the frames of value 0 are left out
        (6, [3, 3])
        >>> index.index.tolist(), index.values.tolist()  # sorted by (task, value)
        ([2, 1, 3, 5, 6, 7], [0.25, 0.5, 1.0, 0.75, 0.875, 1.0])
        >>> index.count(torch.tensor([0, 1]), 0.4, 1.0).tolist()  # frames with 0.4 <= v <= 1
        [2, 3]
        >>> # anchors / positives: |v - g| <= v_thresh, here v in [0.75, 1.0]
        >>> draw = index.draw_within(np.array([0, 1]), 0.875, 0.125,
        ...                          generator=torch.Generator().manual_seed(0))
        >>> draw.index.tolist(), draw.value.tolist(), draw.found.tolist()
        ([3, 7], [1.0, 1.0], [True, True])
        >>> # negatives: |v - g| > v_thresh; every frame of task 1 is within the window
        >>> draw = index.draw_beyond(np.array([0, 1]), 0.875, 0.125,
        ...                          generator=torch.Generator().manual_seed(0))
        >>> draw.index.tolist(), draw.found.tolist()
        ([1, -1], [True, False])
    """

    def __init__(
        self,
        values: torch.Tensor,
        task: torch.Tensor | None = None,
        num_tasks: int | None = None,
        *,
        max_table_size: int = 2**22,
        draw_table_size: int = 2**18,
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
        if values.numel() >= 2**31:  # sorted positions and dataset indices fit in 31 bits
            raise ValueError("ValueIndex supports fewer than 2**31 frames.")
        inferred = int(task.max()) + 1 if task.numel() else 0
        self.num_tasks = inferred if num_tasks is None else int(num_tasks)
        if self.num_tasks < inferred:
            raise ValueError(f"task ids reach {inferred - 1} but num_tasks is {self.num_tasks}.")
        if max_table_size < max(self.num_tasks, 1):
            raise ValueError(f"max_table_size must be at least num_tasks ({self.num_tasks}).")
        keep = (values > 0).nonzero().squeeze(-1)
        keys, order = torch.sort((task[keep] << 32) | float_bits(values[keep]))
        # numpy-allocated copies: large numpy arrays get transparent huge pages, which
        # halve the cost of the random reads of the hot path; the tensors share them
        self._index = keep[order].numpy().copy()
        self._values = values[torch.from_numpy(self._index)].float().numpy().copy()
        self.index, self.values = torch.from_numpy(self._index), torch.from_numpy(self._values)
        self.offsets = torch.searchsorted(keys, torch.arange(self.num_tasks + 1, dtype=torch.long) << 32)
        self._offsets = self.offsets.numpy()
        self._ends = self._offsets[1:]  # _ends[t]: one past task t's last position
        self._table = ValueTable(keys, self.num_tasks, max_table_size, draw_table_size)
        self.binning, self.crowded_share = self._table.binning, self._table.crowded_share
        self._draws = WindowDraws(self._table, self._index, self._values, self._offsets)

    # -- exact edges ---------------------------------------------------------------------
    def first_at_least(self, task: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Sorted position of the first frame of ``task`` with ``value >= x`` (exact).

        On numpy arrays (int64 ``task`` and float32 ``x``, broadcasting together): at a few
        thousand queries the per-operation cost of torch dominates, so callers batch their
        queries into one call.
        """
        return self._table.first_at_least(task, x)

    def _bounds(self, task: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`bounds` on flat numpy arrays: int64 ``task``, float32 ``lo`` and ``hi``."""
        # value <= hi  <=>  not (value >= nextafter(hi)): both ends become "first at least".
        return self._table.edge_bounds(task, lo, np.nextafter(hi, _INF))

    # -- draws (the samplers' hot path) ------------------------------------------------------
    @staticmethod
    def window(g, v_thresh: float) -> tuple[np.ndarray, np.ndarray]:
        """The bucket of a target value ``g`` (paper Sec. IV-B): float32 edges
        ``lo = g - v_thresh`` and ``hi = g + v_thresh``; a frame is within ``v_thresh`` of
        ``g`` when ``lo <= v <= hi`` (float32 arithmetic, compared exactly)."""
        g = _float32(g)
        v = np.float32(v_thresh)
        return g - v, g + v

    @staticmethod
    def _edges(g, v_thresh: float, ndim: int) -> np.ndarray:
        """``[2, ...]`` the window of ``g`` as "first at least" edges: ``lo`` and the float32
        after ``hi`` (``v <= hi`` iff ``v < nextafter(hi)``), shaped to broadcast against
        ``ndim``-dimensional queries."""
        g = _float32(g)
        edges = g + _plus_minus(float(v_thresh), g.ndim)  # g - v == g + (-v) in float32
        np.nextafter(edges[1:], _INF, out=edges[1:])
        return edges.reshape((2,) + (1,) * (ndim - g.ndim) + g.shape)

    def draw_within(self, task, g, v_thresh: float, u=None, *, generator: torch.Generator | None = None) -> ValueDraw:
        """Anchors and positives (Sec. IV-B, Algorithm 1): per query a frame of ``task``
        drawn uniformly among those with ``|V - g| <= v_thresh`` (:meth:`window`).

        ``task``, ``g`` and ``u`` broadcast to the batch shape; ``found`` is False where the
        bucket is empty (the sampler then redraws ``g``).
        """
        task = _int64(task)
        u = self._uniforms(u, generator, task.shape, np.shape(g))
        if u.ndim == 0:  # one query: as a batch of one
            return _one(self.draw_within(task.reshape(1), np.reshape(g, 1), v_thresh, u.reshape(1), generator=generator))
        return self._draws.draw(task, self._edges(g, v_thresh, u.ndim), "within", u, generator)

    def draw_beyond(self, task, g, v_thresh: float, u=None, *, generator: torch.Generator | None = None) -> ValueDraw:
        """Negatives (Sec. IV-B, Algorithm 1): per query a frame of ``task`` drawn uniformly
        among those with ``|V - g| > v_thresh`` (values below or above the window)."""
        task = _int64(task)
        u = self._uniforms(u, generator, task.shape, np.shape(g))
        if u.ndim == 0:
            return _one(self.draw_beyond(task.reshape(1), np.reshape(g, 1), v_thresh, u.reshape(1), generator=generator))
        return self._draws.draw(task, self._edges(g, v_thresh, u.ndim), "beyond", u, generator)

    def draw_triplets(self, task, g, v_thresh: float, u=None, *, generator: torch.Generator | None = None) -> ValueDraw:
        """Anchor, positive and negative of Algorithm 1 in one call.

        Args:
            task: ``[3, ...]`` tasks ``i``, ``j``, ``k`` (rows: anchor, positive, negative).
            g: ``[...]`` float32 target values, one per triplet.
            v_thresh: half-width of the window.
            u: ``[3, ...]`` float64 uniforms (None: drawn from ``generator``).

        Returns:
            ``[3, ...]`` draws: rows 0 and 1 as :meth:`draw_within`, row 2 as :meth:`draw_beyond`.
        """
        task = _int64(task)
        u = self._uniforms(u, generator, task.shape, (1, *np.shape(g)))
        if u.ndim < 1 or u.shape[0] != 3:
            raise ValueError(f"draw_triplets draws [3, ...] (anchor, positive, negative), got shape {u.shape}.")
        return self._draws.draw(task, self._edges(g, v_thresh, u.ndim), "triplet", u, generator)

    def draw_valued(self, task, u=None, *, generator: torch.Generator | None = None) -> ValueDraw:
        """Per query a frame of ``task`` drawn uniformly among its valued frames (``V > 0``):
        the first anchor of the authors' temporal variant."""
        task = _int64(task)
        u = self._uniforms(u, generator, task.shape)
        if u.ndim == 0:
            return _one(self.draw_valued(task.reshape(1), u.reshape(1)))
        first = self._offsets.take(task)
        return self._draws.at(*draw_in_range(first, self._ends.take(task), u))

    def draw_nearest(self, task, target, u=None, *, generator: torch.Generator | None = None) -> ValueDraw:
        """Per query a frame of ``task`` whose value is the nearest to ``target`` (float32
        distances; a tie between a smaller and a larger value goes to the larger), drawn
        uniformly among the frames holding that value: the anchors of the further tasks in
        the authors' temporal variant (docs/reference.md, The sampler as their code runs it)."""
        task, target = np.broadcast_arrays(_int64(task), _float32(target))
        u = self._uniforms(u, generator, task.shape)
        if u.ndim == 0:
            return _one(self.draw_nearest(task.reshape(1), target.reshape(1), u.reshape(1)))
        first, end = self._offsets.take(task), self._ends.take(task)
        # the first value >= target and the one before it: the nearer wins, ties go up
        above = self._table.first_at_least(task, target)
        up = self._values.take(above, mode="clip")
        down = self._values.take(above - 1, mode="clip")
        use_down = (above >= end) | ((above > first) & (target - down < up - target))
        nearest = np.where(use_down, down, up)
        start, stop = self._table.edge_bounds(task.ravel(), nearest.ravel(), np.nextafter(nearest, _INF).ravel())
        return self._draws.at(*draw_in_range(start.reshape(task.shape), stop.reshape(task.shape), u))

    @staticmethod
    def _uniforms(u, generator, *shapes) -> np.ndarray:
        """``u`` as a float64 array, or uniforms of the broadcast of ``shapes`` drawn from ``generator``."""
        if u is None:
            return torch.rand(np.broadcast_shapes(*shapes), dtype=torch.float64, generator=generator).numpy()
        return np.asarray(u, dtype=np.float64)

    # -- construction and summaries --------------------------------------------------------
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
    def nbytes(self) -> int:
        """Memory held by the index's arrays, in bytes."""
        arrays = (self._index, self._values, self._offsets)
        return sum(a.nbytes for a in arrays) + self._table.nbytes + self._draws.nbytes

    @property
    def sizes(self) -> torch.Tensor:
        """``[num_tasks]`` number of valued frames of each task."""
        return self.offsets[1:] - self.offsets[:-1]

    @property
    def num_distinct(self) -> torch.Tensor:
        """``[num_tasks]`` number of distinct values of each task."""
        return torch.from_numpy(np.bincount(self._table.dkeys >> 32, minlength=self.num_tasks))

    def distinct_values(self, task: int) -> torch.Tensor:
        """The sorted distinct values of a task (float64)."""
        lo, hi = np.searchsorted(self._table.dkeys, np.array([task, task + 1], dtype=np.int64) << 32)
        return torch.from_numpy(self._table.dvalue[lo:hi].astype(np.float64))

    def value_range(self, task: int) -> tuple[float, float]:
        """Smallest and largest value of a task (raises if it has no valued frame)."""
        lo, hi = int(self.offsets[task]), int(self.offsets[task + 1])
        if lo == hi:
            raise ValueError(f"task {task} has no frame with a non-zero value.")
        return float(self.values[lo]), float(self.values[hi - 1])

    # -- the same queries on torch tensors ---------------------------------------------------
    def _checked(self, task, lo, hi) -> tuple[torch.Size, np.ndarray, np.ndarray, np.ndarray]:
        task, lo, hi = torch.broadcast_tensors(
            torch.as_tensor(task).long(), torch.as_tensor(lo).float(), torch.as_tensor(hi).float()
        )
        if task.numel() and (int(task.min()) < 0 or int(task.max()) >= self.num_tasks):
            raise ValueError(f"task ids must lie in 0..{self.num_tasks - 1}.")
        return task.shape, *(t.reshape(-1).numpy() for t in (task, lo, hi))

    def bounds(self, task: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sorted positions ``[start, stop)`` of the frames of ``task`` with ``lo <= value <= hi``.

        All arguments broadcast to one batch shape; ``lo > hi`` is an empty range.
        """
        shape, task, lo, hi = self._checked(task, lo, hi)
        start, stop = self._bounds(task, lo, hi)
        return torch.from_numpy(start).view(shape), torch.from_numpy(stop).view(shape)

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
        shape, task, lo, hi = self._checked(task, lo, hi)
        u = torch.rand(task.shape, dtype=torch.float64, generator=generator).numpy()
        edges = np.stack((lo, np.nextafter(hi, _INF)))
        draw = self._draws.draw(task, edges, "beyond" if outside else "within", u, generator)
        return torch.from_numpy(draw.index).view(shape), torch.from_numpy(draw.found).view(shape)

    def gather(self, position: np.ndarray, found: np.ndarray) -> np.ndarray:
        """Dataset indices at sorted ``position`` where ``found``, -1 elsewhere."""
        if not len(self):
            return np.full(position.shape, -1, dtype=np.int64)
        return np.where(found, self._index.take(np.where(found, position, 0)), -1)
