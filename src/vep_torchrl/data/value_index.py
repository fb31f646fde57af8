"""Per-task sorted Monte Carlo values (Algorithm 1, lines 3-4).

The paper keeps, for every task, "a dictionary mapping sorted value estimates to frame
indices" and queries it by binary search. :class:`ValueIndex` is that index as two flat
tensors and answers a whole batch of range queries with one ``torch.searchsorted`` call.

Frames with value 0 (after an episode's last reward) are left out (line 3). The sort key
of a frame is ``(task << 32) | bits(value)``: for non-negative float32 values the IEEE bit
pattern orders like the value, so one int64 ``searchsorted`` over all tasks is exact, with
no floating-point offset between tasks.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from .schema import TASK, VALUE

__all__ = ["ValueIndex"]


def _float_bits(x: torch.Tensor) -> torch.Tensor:
    """int64 keys ordering like the non-negative float32 values ``x`` (negatives -> 0)."""
    return x.float().clamp_min(0.0).contiguous().view(torch.int32).long()


class ValueIndex:
    """Frames of each task sorted by value, for batched "value in [lo, hi]" queries.

    Args:
        values: ``[N]`` non-negative values, one per dataset frame.
        task: ``[N]`` task ids (default: one task).
        num_tasks: number of tasks (default: ``task.max() + 1``); tasks without valued
            frames are allowed here, the samplers decide whether that is an error.

    Attributes:
        index: ``[M]`` dataset indices of the valued frames, sorted by (task, value).
        values: ``[M]`` their values.
        offsets: ``[num_tasks + 1]``; task ``t`` owns positions ``offsets[t]:offsets[t+1]``.
    """

    def __init__(self, values: torch.Tensor, task: torch.Tensor | None = None, num_tasks: int | None = None):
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
        keep = (values > 0).nonzero().squeeze(-1)
        keys = (task[keep] << 32) | _float_bits(values[keep])
        self._keys, order = torch.sort(keys)
        self.index = keep[order]
        self.values = values[self.index].float()
        self.offsets = torch.searchsorted(
            self._keys, torch.arange(self.num_tasks + 1, dtype=torch.long) << 32
        )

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

    def value_range(self, task: int) -> tuple[float, float]:
        """Smallest and largest value of a task (raises if it has no valued frame)."""
        lo, hi = int(self.offsets[task]), int(self.offsets[task + 1])
        if lo == hi:
            raise ValueError(f"task {task} has no frame with a non-zero value.")
        return float(self.values[lo]), float(self.values[hi - 1])

    def bounds(self, task: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Positions ``[start, stop)`` of the frames of ``task`` with ``lo <= value <= hi``.

        All arguments broadcast to one batch shape; the bounds are compared in float32,
        the precision of the stored values.
        """
        task, lo, hi = torch.broadcast_tensors(torch.as_tensor(task).long(), torch.as_tensor(lo), torch.as_tensor(hi))
        if task.numel() and (int(task.min()) < 0 or int(task.max()) >= self.num_tasks):
            raise ValueError(f"task ids must lie in 0..{self.num_tasks - 1}.")
        base = task << 32
        lo32, hi32 = lo.float(), hi.float()
        start = torch.searchsorted(self._keys, base | _float_bits(lo32), side="left")
        stop = torch.searchsorted(self._keys, base | _float_bits(hi32), side="right")
        stop = torch.maximum(stop, start)  # lo > hi: an empty range
        return start, stop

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
        task = torch.as_tensor(task).long()
        start, stop = self.bounds(task, lo, hi)
        task = task.expand_as(start)
        first = self.offsets[task]
        last = self.offsets[task + 1]
        if outside:
            below = start - first
            total = below + (last - stop)
        else:
            total = stop - start
        # float64 draws: u * total stays exact enough to reach every one of 2^31 frames.
        u = torch.rand(start.shape, dtype=torch.float64, generator=generator)
        k = torch.minimum((u * total).long(), (total - 1).clamp_min(0))
        if outside:
            pos = torch.where(k < below, first + k, stop + (k - below))
        else:
            pos = start + k
        found = total > 0
        pos = torch.where(found, pos, 0).clamp_(max=max(len(self) - 1, 0))
        index = torch.where(found, self.index[pos] if len(self) else pos, -1)
        return index, found
