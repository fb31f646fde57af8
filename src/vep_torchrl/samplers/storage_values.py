"""Reading a storage's Monte Carlo values, shared by the value samplers.

:class:`~vep_torchrl.ValueTripletSampler` and :class:`~vep_torchrl.TemporalValueSampler`
build their :class:`~vep_torchrl.ValueIndex` from the same ``[N]`` values and task ids: read
from the storage's value entry (``OfflineDataset.add_values``, the ``MonteCarloValue``
transform) or computed from its rewards (paper Eq. 3) when the sampler is given a
``MonteCarloValue``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from ..data.values import MonteCarloValue

__all__ = ["read_values", "value_token"]


def read_values(
    data: TensorDictBase,
    value_key: NestedKey,
    task_key: NestedKey,
    values: MonteCarloValue | None,
    cursor: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``[N]`` values and task ids of a flat storage, computing values when asked to.

    ``cursor`` is a full ring buffer's last written row: computed values then follow time
    order, oldest row (``cursor + 1``) first, not storage order.
    """
    keys = data.keys(include_nested=True)
    if value_key in keys:
        value = data.get(value_key)
    elif values is not None:
        value = _computed_values(data, values, cursor)
    else:
        raise KeyError(
            f"the storage has no {value_key!r} entry: add Monte Carlo values first "
            "(OfflineDataset.add_values(gamma=...), the MonteCarloValue transform), or pass "
            "values=MonteCarloValue(gamma=...) to compute them from the rewards."
        )
    value = value.reshape(len(data), -1)
    if value.shape[1] != 1:
        raise ValueError(f"{value_key!r} must hold one value per frame, got shape {tuple(value.shape)}.")
    task = data.get(task_key).reshape(-1).long() if task_key in keys else torch.zeros(len(data), dtype=torch.long)
    return value.reshape(-1), task


def _computed_values(data: TensorDictBase, values: MonteCarloValue, cursor: int | None) -> torch.Tensor:
    n = len(data)
    needed = data.select(*values.in_keys, values.task_key, values.episode_key, values.step_key, strict=False)
    if cursor is None or cursor == n - 1:
        return values.compute(needed)
    order = (torch.arange(n) + cursor + 1) % n  # oldest row first
    out = torch.empty(n, dtype=torch.float32)
    out[order] = values.compute(needed[order]).float()
    return out


def value_token(storage, value_key: NestedKey) -> int | None:
    """Where the storage's value entry lives in memory (``None`` without one): a sampler's
    cache token, since replacing the entry (``add_values`` with another ``gamma``) does not
    write through the buffer."""
    content = getattr(storage, "_storage", None)
    if not isinstance(content, TensorDictBase):
        return None
    value = content.get(value_key, None)
    return None if value is None else value.untyped_storage().data_ptr()
