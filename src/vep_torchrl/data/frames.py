"""Arrays of whole episodes as the flat TensorDict of the dataset contract (docs/design.md,
The dataset contract): pixels, ("next", reward / done / terminated / truncated), episode,
task and step."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from .memmap_io import check_key
from .schema import DONE, EPISODE, PIXELS, REWARD, STEP, TASK, TERMINATED, TRUNCATED

__all__ = ["as_tensor", "frames_to_tensordict"]


def as_tensor(name: str, x: Any) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, torch.Tensor):
        return x
    return torch.as_tensor(x)


def _flag(name: str, x: Any, n: int) -> torch.Tensor:
    t = as_tensor(name, x).reshape(-1)
    if t.numel() != n:
        raise ValueError(f"{name} has {t.numel()} entries for {n} frames.")
    return t.bool()


def frames_to_tensordict(
    pixels: Any,
    reward: Any,
    *,
    done: Any = None,
    terminated: Any = None,
    truncated: Any = None,
    task: int | Any = 0,
    episode_offset: int = 0,
    extra: Mapping[str, Any] | None = None,
    allow_open_end: bool = False,
) -> TensorDict:
    """Build the flat TensorDict of the dataset contract (docs/design.md) from arrays of whole episodes.

    ``pixels`` is uint8 ``[N, C, H, W]`` (or ``[N, H, W]`` for one channel); episode ends
    come from ``done`` and/or ``terminated``/``truncated`` (``done = terminated | truncated``;
    with only ``done``, every end counts as terminated). Episode ids are numbered from
    ``episode_offset`` and steps from 0 within each episode.
    """
    px = as_tensor("pixels", pixels)
    if px.dtype != torch.uint8:
        raise ValueError(
            f"pixels must be uint8 images, got {px.dtype}; convert them with "
            "(x * 255).round().clamp(0, 255).to(torch.uint8) if they are floats in [0, 1]."
        )
    if px.ndim == 3:
        px = px.unsqueeze(1)
    if px.ndim != 4:
        raise ValueError(
            f"pixels must have shape [N, C, H, W] (or [N, H, W]), got {tuple(px.shape)}."
        )
    n = px.shape[0]
    rew = as_tensor("reward", reward).reshape(-1)
    if rew.numel() != n:
        raise ValueError(f"reward has {rew.numel()} entries for {n} frames of pixels.")
    if done is None and terminated is None and truncated is None:
        raise ValueError("give the episode ends: done, or terminated and/or truncated.")
    zeros = torch.zeros(n, dtype=torch.bool)
    term = _flag("terminated", terminated, n) if terminated is not None else None
    trunc = _flag("truncated", truncated, n) if truncated is not None else None
    if done is not None:
        d = _flag("done", done, n)
        if term is None and trunc is None:
            term, trunc = d, zeros
        elif term is None:
            term = d & ~trunc
        elif trunc is None:
            trunc = d & ~term
        if not torch.equal(d, term | trunc):
            i = int((d != (term | trunc)).nonzero()[0])
            raise ValueError(f"done differs from terminated | truncated at frame {i}.")
    else:
        term = term if term is not None else zeros
        trunc = trunc if trunc is not None else zeros
    d = term | trunc
    if n and not bool(d[-1]):
        if not allow_open_end:
            raise ValueError(
                f"the last frame ({n - 1}) does not end an episode. Pass whole episodes, or "
                "allow_open_end=True to mark the last one truncated there."
            )
        trunc = trunc.clone()
        trunc[-1] = True
        d = term | trunc
    ep = torch.cumsum(d, 0) - d.long()
    idx = torch.arange(n)
    is_start = torch.ones(n, dtype=torch.bool)
    is_start[1:] = d[:-1]
    step = idx - torch.cummax(torch.where(is_start, idx, 0), 0).values if n else idx
    if isinstance(task, int):
        task_t = torch.full((n,), task, dtype=torch.long)
    else:
        task_t = as_tensor("task", task).reshape(-1).long()
        if task_t.numel() != n:
            raise ValueError(f"task has {task_t.numel()} entries for {n} frames.")
    td = TensorDict(
        {
            PIXELS: px,
            REWARD: rew.float().unsqueeze(-1),
            DONE: d.unsqueeze(-1),
            TERMINATED: term.unsqueeze(-1),
            TRUNCATED: trunc.unsqueeze(-1),
            EPISODE: ep + episode_offset,
            TASK: task_t,
            STEP: step,
        },
        batch_size=[n],
    )
    for key, value in (extra or {}).items():
        check_key(key)
        v = as_tensor(key, value)
        if v.shape[:1] != (n,):
            raise ValueError(f"extra key {key!r} has shape {tuple(v.shape)}; it needs {n} rows.")
        td.set(key, v)
    return td
