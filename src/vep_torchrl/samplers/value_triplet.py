"""The VEP sampler: (anchor, positive, negative) triplets matched by Monte Carlo value.

Paper Sec. IV-B and Algorithm 1: draw ``g ~ U(0, 1]`` and three tasks ``(i, j, k)``; the
anchor is a frame of task ``i`` and the positive a frame of task ``j``, both with
``|v - g| <= v_thresh``; the negative is a frame of task ``k`` with ``|v - g| > v_thresh``.
Frames with value 0 are never drawn.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..data.schema import TASK, VALUE
from ..data.value_index import ValueIndex
from ..data.values import MonteCarloValue
from .base import IndexedSampler
from .intervals import IntervalTable, clip_intervals, cover, intersect
from .storage_values import read_values, value_token

__all__ = ["ValueTripletSampler"]

TaskChoice = Literal["any", "same", "other"]
_CHOICES = ("any", "same", "other")


@dataclass
class _TripletIndex:
    values: ValueIndex
    tasks: np.ndarray  # task ids that anchors are drawn from
    feasible: IntervalTable | None  # the feasible g of every task triple (negative_from="g")
    num_tasks: int

    task_ranges: np.ndarray  # [3, 1]: how many tasks each role's uniform picks among

    def __post_init__(self):
        self.identity_tasks = bool(np.array_equal(self.tasks, np.arange(self.tasks.size)))
        self.last_pick = self.task_ranges - 1


class ValueTripletSampler(IndexedSampler):
    """Value-matched triplets across tasks (paper Sec. IV-B, Algorithm 1).

    ``sample`` returns a ``[B, 3]`` index (anchor, positive, negative) into the storage, so
    ``TensorDictReplayBuffer.sample()`` yields a ``[B, 3]`` TensorDict, with two entries
    added per triplet: ``"g"`` (float32, the drawn value) and ``"sampled_task"`` (the tasks
    ``i, j, k`` along the last dimension).

    ``g`` is float32, the precision of the stored values, and the window edges
    ``lo = g - v_thresh`` and ``hi = g + v_thresh`` are computed in float32: anchor and
    positive have ``lo <= v <= hi``, the negative ``v < lo`` or ``v > hi``, bit for bit.

    Empty buckets: when, for the drawn tasks, some bucket is empty, ``g`` is redrawn (tasks
    kept). Redrawing until success makes ``g`` uniform over the *feasible set* of the task
    triple; the sampler computes that set exactly when it builds its index and redraws from
    it once, so a batch never loops and never fails. ``stats["redraws"]`` counts redrawn
    triplets and :meth:`feasible_fraction` reports, per triple, the share of ``(0, 1]`` that
    needs no redraw. A configuration with a triple whose feasible set is empty (e.g.
    ``v_thresh`` smaller than the gaps between a task's values, or a task whose values never
    come near another's) is an error naming the tasks and what to change.

    Args:
        v_thresh: half-width of the value window (the paper uses 0.03 to 0.15).
        value_key: the Monte Carlo value entry (``"mc_value"``).
        task_key: the task id entry; a storage without it is one task.
        tasks: task ids to draw from (default: every task in the storage).
        positive_task: task ``j`` relative to the anchor's ``i``: ``"any"`` (independent,
            the default), ``"same"`` or ``"other"`` (a different task, needs two tasks).
        negative_task: task ``k`` relative to ``i``, same choices.
        negative_from: ``"g"`` (the paper's text: the negative is beyond ``v_thresh`` of
            ``g``) or ``"anchor"`` (Algorithm 1, line 257: beyond ``v_thresh`` of the
            anchor's value). With ``"anchor"``, triplets whose negative task has no such
            frame are redrawn, at most ``max_redraws`` times.
        values: a :class:`~vep_torchrl.MonteCarloValue` used to compute values from the
            storage's rewards when it holds no ``value_key`` (buffers filled online).
        task_names: names for error messages, indexed by task id.
        max_redraws: rounds of redraws before an error (only float32 edge cases and
            ``negative_from="anchor"`` need more than one).
        draw_ahead: batches drawn per call and served one by one (8: about 1.4x the
            index-only throughput, same draws; 1: one batch per call), see
            :class:`~vep_torchrl.samplers.IndexedSampler`.

    Examples:
        >>> from vep_torchrl import ValueTripletSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> data = data.add_values(gamma=0.95, reset_on_reward=True)
        >>> rb = data.as_replay_buffer(ValueTripletSampler(v_thresh=0.1), batch_size=32)
        >>> rb.sample().shape
        torch.Size([32, 3])
    """

    def __init__(
        self,
        v_thresh: float,
        *,
        value_key: NestedKey = VALUE,
        task_key: NestedKey = TASK,
        tasks: Sequence[int] | None = None,
        positive_task: TaskChoice = "any",
        negative_task: TaskChoice = "any",
        negative_from: Literal["g", "anchor"] = "g",
        values: MonteCarloValue | None = None,
        task_names: Sequence[str] | None = None,
        max_redraws: int = 16,
        draw_ahead: int = 8,
    ):
        super().__init__(draw_ahead=draw_ahead)
        if not (isinstance(v_thresh, numbers.Real) and 0.0 < float(v_thresh) < 1.0):
            raise ValueError(f"v_thresh must lie in (0, 1) (g and the values lie in (0, 1]), got {v_thresh!r}.")
        for name, choice in (("positive_task", positive_task), ("negative_task", negative_task)):
            if choice not in _CHOICES:
                raise ValueError(f"{name} must be one of {_CHOICES}, got {choice!r}.")
        if negative_from not in ("g", "anchor"):
            raise ValueError(f"negative_from must be 'g' or 'anchor', got {negative_from!r}.")
        if max_redraws < 1:
            raise ValueError(f"max_redraws must be >= 1, got {max_redraws}.")
        if tasks is not None:
            tasks = sorted({int(t) for t in tasks})
            if not tasks or tasks[0] < 0:
                raise ValueError(f"tasks must be a non-empty list of task ids >= 0, got {tasks}.")
        self.v_thresh = float(v_thresh)
        self.value_key = value_key
        self.task_key = task_key
        self.tasks = tasks
        self.positive_task = positive_task
        self.negative_task = negative_task
        self.negative_from = negative_from
        self.values = values
        self.task_names = list(task_names) if task_names is not None else None
        self.max_redraws = int(max_redraws)

    def config(self) -> dict[str, Any]:
        return {
            "v_thresh": self.v_thresh,
            "value_key": self.value_key,
            "task_key": self.task_key,
            "tasks": self.tasks,
            "positive_task": self.positive_task,
            "negative_task": self.negative_task,
            "negative_from": self.negative_from,
            "values": None if self.values is None else self.values.config(),
            "max_redraws": self.max_redraws,
            **super().config(),
        }

    def _name(self, t: int) -> str:
        if self.task_names is not None and t < len(self.task_names):
            return f"task {self.task_names[t]!r} ({t})"
        return f"task {t}"

    # -- index ----------------------------------------------------------------------------
    def _cache_token(self, storage) -> Any:
        # Replacing the value entry (OfflineDataset.add_values with another gamma) does not
        # write through the buffer: the entry's memory tells.
        return value_token(storage, self.value_key)

    def _build(self, data: TensorDictBase, storage) -> _TripletIndex:
        values, task = read_values(data, self.value_key, self.task_key, self.values, self._ring_cursor(storage))
        num_tasks = int(task.max()) + 1
        if self.tasks is not None and self.tasks[-1] >= num_tasks:
            raise ValueError(f"tasks={self.tasks} but the storage holds task ids 0..{num_tasks - 1} only.")
        index = ValueIndex(values, task, num_tasks)
        if len(index) and float(index.values.max()) > 1.0 + 1e-6:
            raise ValueError(
                f"values reach {float(index.values.max()):.4g} but g is drawn from (0, 1]: compute them "
                "with normalize=True (per task) or reset_on_reward=True so they lie in (0, 1]."
            )
        present = torch.bincount(task, minlength=num_tasks) > 0
        tasks = self.tasks if self.tasks is not None else present.nonzero().squeeze(-1).tolist()
        for t in tasks:
            if int(index.sizes[t]) == 0:
                why = "it has no frames" if not present[t] else "none of its frames has a value > 0"
                raise ValueError(
                    f"{self._name(t)} cannot be sampled: {why}. Its episodes need a positive reward; "
                    f"drop it with tasks=[...]."
                )
        for name, choice in (("positive_task", self.positive_task), ("negative_task", self.negative_task)):
            if choice == "other" and len(tasks) < 2:
                raise ValueError(f"{name}='other' needs at least two tasks, the storage offers {tasks}.")
        feasible = self._feasible_sets(index, tasks) if self.negative_from == "g" else None
        ranges = [len(tasks)] + [len(tasks) - 1 if c == "other" else len(tasks) for c in (self.positive_task, self.negative_task)]
        return _TripletIndex(index, np.array(tasks, dtype=np.int64), feasible, num_tasks, np.array(ranges)[:, None])

    def _triples(self, tasks: list[int]):
        """Every (i, j, k) the task choices can draw."""

        def allowed(choice: str, anchor: int, other: int) -> bool:
            return choice == "any" or (choice == "same") == (anchor == other)

        for i in tasks:
            for j in tasks:
                for k in tasks:
                    if allowed(self.positive_task, i, j) and allowed(self.negative_task, i, k):
                        yield i, j, k

    def _feasible_sets(self, index: ValueIndex, tasks: list[int]) -> IntervalTable:
        """For every allowed (i, j, k), the g in (0, 1] with all three buckets non-empty."""
        v = self.v_thresh
        near = {t: clip_intervals(cover(index.distinct_values(t), v), 0.0, 1.0) for t in tasks}
        far = {}
        for t in tasks:
            lo, hi = index.value_range(t)
            # some value < g - v (g > lo + v) or some value > g + v (g < hi - v)
            far[t] = clip_intervals(torch.tensor([[0.0, hi - v], [lo + v, 1.0]], dtype=torch.float64), 0.0, 1.0)
            if far[t].shape[0] == 2 and far[t][1, 0] <= far[t][0, 1]:
                far[t] = torch.tensor([[0.0, 1.0]], dtype=torch.float64)
        n = index.num_tasks
        sets = [torch.zeros(0, 2, dtype=torch.float64)] * (n**3)
        for i, j, k in self._triples(tasks):
            both = intersect(near[i], near[j])
            if both.shape[0] == 0:
                raise ValueError(self._no_overlap_message(index, i, j))
            sets[(i * n + j) * n + k] = found = intersect(both, far[k])
            if found.shape[0] == 0:
                lo, hi = index.value_range(k)
                raise ValueError(
                    f"no g in (0, 1] has an anchor of {self._name(i)} and a positive of {self._name(j)} "
                    f"within v_thresh={v} together with a negative of {self._name(k)} beyond it: "
                    f"{self._name(k)}'s values span only [{lo:.4g}, {hi:.4g}]. Lower v_thresh, or "
                    "exclude that task with tasks=[...]."
                )
        return IntervalTable(sets)

    def _no_overlap_message(self, index: ValueIndex, i: int, j: int) -> str:
        gaps = []
        for t in {i, j}:
            d = index.distinct_values(t)
            gap = float((d[1:] - d[:-1]).max()) if d.numel() > 1 else 0.0
            lo, hi = index.value_range(t)
            gaps.append(f"{self._name(t)}'s values span [{lo:.4g}, {hi:.4g}] with gaps up to {gap:.4g}")
        return (
            f"no g in (0, 1] has frames of {self._name(i)} and {self._name(j)} both within "
            f"v_thresh={self.v_thresh} of it ({'; '.join(gaps)}). Raise v_thresh, or draw "
            "positives from the anchor's task (positive_task='same'), or drop a task with tasks=[...]."
        )

    def feasible_fraction(self, storage) -> dict[tuple[int, int, int], float]:
        """Per allowed task triple, the share of ``g`` in ``(0, 1]`` drawn without a redraw."""
        ix = self.index_for(storage)
        if ix.feasible is None:
            raise ValueError("feasible_fraction needs negative_from='g'.")
        n = ix.num_tasks
        tasks = ix.tasks.tolist()
        return {(i, j, k): float(ix.feasible.measure[(i * n + j) * n + k]) for i, j, k in self._triples(tasks)}

    # -- draws ----------------------------------------------------------------------------
    # numpy from here on: see data/segments.py for why; every uniform comes from the
    # buffer's torch generator.
    def _draw_tasks(self, ix: _TripletIndex, u: np.ndarray) -> np.ndarray:
        """Tasks ``[3, b]`` (anchor, positive, negative) from uniforms ``[3, b]``."""
        picks = np.minimum((u * ix.task_ranges).astype(np.int64), ix.last_pick)
        num = ix.tasks.size
        for row, choice in ((1, self.positive_task), (2, self.negative_task)):
            if choice == "same":
                picks[row] = picks[0]
            elif choice == "other":  # one of the num - 1 other tasks, as an offset
                picks[row] = (picks[0] + 1 + picks[row]) % num
        return picks if ix.identity_tasks else ix.tasks.take(picks)

    def _triplets(self, ix: _TripletIndex, g: np.ndarray, tasks: np.ndarray, u: np.ndarray, generator):
        """Index ``[3, b]`` and success ``[3, b]`` for float32 ``g [b]``, ``tasks [3, b]``, uniforms ``[3, b]``.

        Entries that fail hold -1; the caller redraws their rows.
        """
        vi = ix.values
        if self.negative_from == "g":
            draw = vi.draw_triplets(tasks, g, self.v_thresh, u, generator=generator)
            return draw.index, draw.found
        # the negative's window is centred on the anchor's value
        near = vi.draw_within(tasks[:2], g, self.v_thresh, u[:2], generator=generator)
        far = vi.draw_beyond(tasks[2], near.value[0], self.v_thresh, u[2], generator=generator)
        return np.concatenate([near.index, far.index[None]]), np.concatenate([near.found, far.found[None]])

    def _redraw_g(self, ix: _TripletIndex, tasks: np.ndarray, u: np.ndarray) -> np.ndarray:
        if ix.feasible is None:
            return (1.0 - u).astype(np.float32)
        n = ix.num_tasks
        g = ix.feasible.sample((tasks[0] * n + tasks[1]) * n + tasks[2], u).astype(np.float32)
        return np.maximum(g, np.finfo(np.float32).tiny)  # a set reaching 0 must still give g > 0

    def _draw(self, ix: _TripletIndex, batch_size: int, generator) -> tuple[torch.Tensor, dict]:
        u = torch.rand(7, batch_size, dtype=torch.float64, generator=generator).numpy()
        # U(0, 1] in float32, the values' precision; 1 - u is taken in float64 so that it
        # never rounds to 0
        g = (1.0 - u[0]).astype(np.float32)
        tasks = self._draw_tasks(ix, u[1:4])
        index, found = self._triplets(ix, g, tasks, u[4:], generator)
        if not found.all():
            rows = (~found.all(0)).nonzero()[0]
            for _ in range(self.max_redraws):
                self.stats["redraws"] += rows.size
                u_rows = torch.rand(4, rows.size, dtype=torch.float64, generator=generator).numpy()
                g[rows] = self._redraw_g(ix, tasks[:, rows], u_rows[0])
                index[:, rows], found_rows = self._triplets(ix, g[rows], tasks[:, rows], u_rows[1:], generator)
                rows = rows[~found_rows.all(0)]
                if rows.size == 0:
                    break
            else:
                i, j, k = tasks[:, rows[0]].tolist()
                raise RuntimeError(
                    f"{rows.size} triplets found no frames after {self.max_redraws} redraws, e.g. anchor "
                    f"{self._name(i)}, positive {self._name(j)}, negative {self._name(k)}: the negative task "
                    f"rarely has values beyond v_thresh={self.v_thresh} of the anchor's. Lower v_thresh, "
                    "use negative_from='g', or raise max_redraws."
                )
        # role-major arrays, returned as [B, 3] views
        return torch.from_numpy(index).T, {"g": torch.from_numpy(g), "sampled_task": torch.from_numpy(tasks).T}
