"""The toy climbing task: ``env=toy:<task number>``, value visible in the frames; it
learns in seconds (a larger learning rate, smaller batches). Its dataset comes from
:func:`vep_torchrl.data.make_toy_dataset` (``vep toy``), not from a collector."""

from __future__ import annotations

import functools
from typing import Any

from ..envs import ToyClimbEnv
from ..rl.ppo import serial_envs
from ..suite import Suite, register_suite

__all__ = ["TOY"]


def _task_name(name: str) -> str:
    if not str(name).isdigit():
        raise ValueError(f"toy tasks are numbers (toy:0, toy:1, ...), got {name!r}.")
    return str(int(name))


def _make_env(task: str, env_kwargs: dict[str, Any], encoder) -> Any:
    if encoder is not None:  # toy frames are drawn at any size: match the checkpoint's (recorded in config.json)
        env_kwargs.setdefault("size", encoder.image_size)
    return functools.partial(serial_envs, functools.partial(ToyClimbEnv, int(task), **env_kwargs))


TOY = register_suite(Suite(
    name="toy",
    description="the toy climbing task (value visible in the frames)",
    tasks=("0", "1", "2"),
    task_name=_task_name,
    make_env=_make_env,
    env_classes=lambda: [ToyClimbEnv],
    env_skip=frozenset({"task"}),
    env_defaults={"track": 8, "max_steps": 12},
    ppo_defaults={"num_envs": 4, "frames_per_batch": 512, "total_frames": 12_288, "epochs": 4, "minibatch": 128,
                  "lr": 1e-3, "clip_value": None},
))
