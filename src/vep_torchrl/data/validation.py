"""Checks of the dataset contract (docs/design.md, The dataset contract) and the summary ``vep inspect`` prints."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase

from .schema import (
    DONE,
    EPISODE,
    PIXELS,
    REWARD,
    STATE,
    STEP,
    TASK,
    TERMINATED,
    TRUNCATED,
    VALUE,
    DatasetMetadata,
    first_boundary_mismatch,
    first_step_mismatch,
)
from .values import monte_carlo_values, normalize_per_task

__all__ = ["DatasetProblem", "episode_returns", "summarize_dataset", "validate_dataset"]


@dataclass(frozen=True)
class DatasetProblem:
    """One thing wrong with a dataset: the key it concerns and what is wrong.

    :meth:`OfflineDataset.validate` returns a list of them (empty for a valid dataset).

    Args:
        key: the entry concerned (nested keys joined by ``/``, e.g. ``"next/done"``), or
            ``"metadata"``, ``"data"``.
        cause: what is wrong, as a sentence.

    Examples:
        >>> from vep_torchrl import OfflineDataset, make_toy_dataset
        >>> ds = make_toy_dataset(num_tasks=1, episodes_per_task=2, track=4, max_steps=20, size=16)
        >>> ds.validate()
        []
        >>> bad = ds.data.clone()
        >>> bad["step"] = bad["step"] + 1  # steps must start at 0
        >>> problem = OfflineDataset(bad, ds.metadata).validate()[0]
        >>> problem.key, str(problem)
        ('step', 'step: the first frame has step 1, not 0')
    """

    key: str
    cause: str

    def __str__(self) -> str:
        return f"{self.key}: {self.cause}"


def _key(k) -> str:
    return "/".join(k) if isinstance(k, tuple) else str(k)


def _first(mask: torch.Tensor) -> int:
    return int(mask.nonzero()[0])


_SCHEMA = {
    PIXELS: (torch.uint8, None),
    REWARD: (None, (1,)),
    DONE: (torch.bool, (1,)),
    TERMINATED: (torch.bool, (1,)),
    TRUNCATED: (torch.bool, (1,)),
    EPISODE: (torch.int64, ()),
    TASK: (torch.int64, ()),
    STEP: (torch.int64, ()),
}


def validate_dataset(
    data: TensorDictBase,
    metadata: DatasetMetadata,
    value_config: Mapping[str, Any] | None = None,
) -> list[DatasetProblem]:
    """Every violation of the dataset contract found in ``data`` and its metadata.

    The optional ``"state"`` is checked apart: the frames' checks do not need it, so a bad
    state never hides their problems, nor theirs its own."""
    problems = _check_frames(data, metadata, value_config)
    if STATE in data.keys():
        problems.extend(_check_state(data.get(STATE)))
    return problems


def _check_state(state: torch.Tensor) -> list[DatasetProblem]:
    """The problems of an optional ``"state"``: uint8 or floating ``[N, D]``, ``D >= 1``,
    finite. Its rows are the frames' by construction (a TensorDict of batch size ``[N]``
    holds nothing else, and loading refuses a file of another length)."""
    shape = tuple(state.shape)
    if state.ndim != 2 or shape[1] == 0:
        fix = {1: "store it as [N, 1] (state.unsqueeze(-1))", 2: "leave the key out when there is no state"}.get(
            state.ndim, "flatten it to one row per frame (state.flatten(1))")
        return [DatasetProblem(STATE, f"shape is {shape}, expected [N, D] with D >= 1 values per frame: {fix}")]
    if state.dtype != torch.uint8 and not state.is_floating_point():
        return [DatasetProblem(STATE, f"dtype is {state.dtype}, expected uint8 (raw bytes such as ALE RAM) or a float "
                                      "dtype: convert it with state.float()")]
    if state.is_floating_point():
        finite = torch.isfinite(state)
        rows = ~finite.all(dim=1)
        if bool(rows.any()):
            i = _first(rows)
            j = _first(~finite[i])
            return [DatasetProblem(STATE, f"non-finite value {state[i, j].item()} at frame {i} (column {j}; "
                                          f"{int(rows.sum())} frame(s) in all): the simulator gave no valid state "
                                          "there; re-collect those episodes, or drop the key (data.exclude('state'))")]
    return []


def _check_frames(data, metadata, value_config) -> list[DatasetProblem]:
    """The contract's problems apart from the optional state."""
    problems: list[DatasetProblem] = []

    def bad(key, cause: str) -> None:
        problems.append(DatasetProblem(_key(key), cause))

    n = data.numel()
    keys = set(data.keys(include_nested=True, leaves_only=True))
    for key, (dtype, tail) in _SCHEMA.items():
        if key not in keys:
            bad(key, "missing")
            continue
        t = data.get(key)
        if dtype is not None and t.dtype != dtype:
            bad(key, f"dtype is {t.dtype}, expected {dtype}")
        if tail is not None and tuple(t.shape[1:]) != tail:
            bad(key, f"shape is {tuple(t.shape)}, expected {(n, *tail)}")
    if PIXELS in keys:
        shape = tuple(data.get(PIXELS).shape[1:])
        if len(shape) != 3:
            bad(PIXELS, f"shape is {(n, *shape)}, expected [N, C, H, W]")
        if tuple(metadata.frame_shape) != shape:
            bad(PIXELS, f"frames are {shape} but metadata.json says {tuple(metadata.frame_shape)}")
    if metadata.num_frames != n:
        bad("metadata", f"num_frames is {metadata.num_frames} but the data holds {n} frames")
    if problems or n == 0:
        if n == 0:
            bad("data", "the dataset holds no frames")
        return problems  # the checks below need the schema

    reward = data.get(REWARD).reshape(-1)
    done = data.get(DONE).reshape(-1)
    term = data.get(TERMINATED).reshape(-1)
    trunc = data.get(TRUNCATED).reshape(-1)
    episode = data.get(EPISODE)
    task = data.get(TASK)
    step = data.get(STEP)

    if reward.is_floating_point() and not bool(torch.isfinite(reward).all()):
        i = _first(~torch.isfinite(reward))
        bad(REWARD, f"non-finite reward {reward[i].item()} at frame {i}")
    if not torch.equal(done, term | trunc):
        bad(DONE, f"differs from terminated | truncated at frame {_first(done != (term | trunc))}")
    if bool((term & trunc).any()):
        bad(TRUNCATED, f"frame {_first(term & trunc)} is both terminated and truncated")
    if not bool(done[-1]):
        bad(DONE, f"the last frame ({n - 1}) does not end an episode")
    mismatch = first_boundary_mismatch(episode, done)
    if mismatch is not None:
        i, cause = mismatch
        bad(EPISODE, f"{cause} at frames {i}->{i + 1}: episodes must be contiguous and time-ordered")
    n_episodes = int((episode[1:] != episode[:-1]).sum()) + 1
    if torch.unique(episode).numel() != n_episodes:
        bad(EPISODE, "an episode id appears in more than one run of frames: ids must be unique")
    if n_episodes != metadata.num_episodes:
        bad("metadata", f"num_episodes is {metadata.num_episodes} but the data holds {n_episodes}")
    if int(step[0]) != 0:
        bad(STEP, f"the first frame has step {int(step[0])}, not 0")
    i = first_step_mismatch(step, done)
    if i is not None:
        bad(STEP, f"step goes {int(step[i])} -> {int(step[i + 1])} at frames {i}->{i + 1}")
    if bool(((task < 0) | (task >= len(metadata.tasks))).any()):
        bad(TASK, f"ids must lie in 0..{len(metadata.tasks) - 1} (the tasks in metadata.json)")
    elif bool(((task[1:] != task[:-1]) & ~done[:-1]).any()):
        i = _first((task[1:] != task[:-1]) & ~done[:-1])
        bad(TASK, f"the task changes inside an episode at frames {i}->{i + 1}")

    if VALUE in keys and bool(torch.isfinite(reward).all()):
        problems.extend(_check_values(data, metadata, value_config, reward, done, task))
    return problems


def _check_values(data, metadata, value_config, reward, done, task) -> list[DatasetProblem]:
    value = data.get(VALUE)
    out = []
    if value.shape != (data.numel(),) or value.dtype != torch.float32:
        return [DatasetProblem(VALUE, f"expected float32 [N], got {value.dtype} {tuple(value.shape)}")]
    if not bool(torch.isfinite(value).all()):
        return [DatasetProblem(VALUE, f"non-finite value at frame {_first(~torch.isfinite(value))}")]
    if value_config is None:
        return [DatasetProblem(VALUE, "present without the settings it was computed with (values/config.json)")]
    expected = monte_carlo_values(
        reward,
        done,
        gamma=value_config["gamma"],
        reset_on_reward=value_config["reset_on_reward"],
        binarize=value_config["binarize"],
        allow_open_end=True,  # an open end is reported on its own above
    )
    if value_config.get("normalize"):
        expected = normalize_per_task(expected, task)
    mismatch = ~torch.isclose(value, expected, rtol=1e-5, atol=1e-7)
    if bool(mismatch.any()):
        i = _first(mismatch)
        out.append(
            DatasetProblem(
                VALUE,
                f"{int(mismatch.sum())} value(s) disagree with the rewards under {dict(value_config)} "
                f"(first at frame {i}: stored {value[i].item():.6g}, expected {expected[i].item():.6g}); "
                "recompute them with add_values()",
            )
        )
    for t, info in enumerate(metadata.tasks):
        in_task = task == t
        if bool(in_task.any()) and not bool((value[in_task] > 0).any()):
            out.append(DatasetProblem(VALUE, f"task {info.name!r} has no frame with a non-zero value"))
    return out


def _quantiles(x: torch.Tensor) -> dict[str, float] | None:
    """Min, quartiles and max (linear interpolation), the shape of a return distribution."""
    if not x.numel():
        return None
    q = torch.quantile(x.double(), torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0], dtype=torch.float64))
    return dict(zip(("min", "q25", "median", "q75", "max"), (float(v) for v in q), strict=True))


def summarize_dataset(data: TensorDictBase, metadata: DatasetMetadata, bins: int = 10) -> dict[str, Any]:
    """Per-task counts (frames, episodes, rewards, lengths, returns and their quartiles), a
    value histogram, and the optional state's width and dtype (``None`` without one)."""
    reward = data.get(REWARD).reshape(-1).double()
    done = data.get(DONE).reshape(-1)
    episode = data.get(EPISODE)
    task = data.get(TASK)
    value = data.get(VALUE) if VALUE in data.keys() else None
    tasks = []
    for t, info in enumerate(metadata.tasks):
        m = task == t
        ep_ids, ep_index = torch.unique(episode[m], return_inverse=True)
        lengths = torch.bincount(ep_index, minlength=ep_ids.numel())
        returns = torch.zeros(ep_ids.numel(), dtype=torch.float64).index_add_(0, ep_index, reward[m])
        row: dict[str, Any] = {
            "task": info.name,
            "frames": int(m.sum()),
            "episodes": int(ep_ids.numel()),
            "terminated_episodes": int((done[m] & data.get(TERMINATED).reshape(-1)[m]).sum()),
            "rewarded_frames": int((reward[m] > 0).sum()),
            "negative_reward_frames": int((reward[m] < 0).sum()),
            "episode_length_mean": float(lengths.double().mean()) if lengths.numel() else 0.0,
            "episode_length_min": int(lengths.min()) if lengths.numel() else 0,
            "episode_length_max": int(lengths.max()) if lengths.numel() else 0,
            "episode_return_mean": float(returns.mean()) if returns.numel() else 0.0,
            "episode_return_quantiles": _quantiles(returns),
            "episodes_with_reward": int((returns > 0).sum()),
        }
        if value is not None:
            v = value[m]
            pos = v[v > 0]
            row["valued_frames"] = int(pos.numel())
            if pos.numel():
                hi = max(1.0, float(pos.max()))
                counts = torch.histc(pos.double(), bins=bins, min=0.0, max=hi)
                row["value_histogram"] = {
                    "edges": [hi * i / bins for i in range(bins + 1)],
                    "counts": [int(c) for c in counts],
                }
        tasks.append(row)
    state = data.get(STATE) if STATE in data.keys() else None
    return {
        "frames": data.numel(),
        "episodes": metadata.num_episodes,
        "frame_shape": list(metadata.frame_shape),
        "keys": sorted(_key(k) for k in data.keys(include_nested=True, leaves_only=True)),
        # what the state-ceiling diagnostic needs: whether it is there, how wide (values per frame)
        "state": None if state is None else {"width": math.prod(state.shape[1:]), "dtype": str(state.dtype).removeprefix("torch.")},
        "tasks": tasks,
    }


def episode_returns(summary: dict[str, Any]) -> dict[str, dict[str, float]]:
    """A behaviour policy's quality at a glance, per task of a :func:`summarize_dataset`
    summary: its raw episode returns (sums of unclipped rewards): episodes, mean, median,
    min and max."""
    return {t["task"]: {"episodes": t["episodes"], "mean": t["episode_return_mean"],
                        **{k: t["episode_return_quantiles"][k] for k in ("median", "min", "max")}}
            for t in summary["tasks"] if t["episodes"]}
