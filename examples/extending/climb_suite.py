"""A plugin with a benchmark suite of its own: ``climb``, demonstrations included (docs/extending.md).

A suite tells every command what a benchmark is: its tasks, its env, the env's and PPO's
defaults and, to pretrain on it, a collector of demonstrations. This one wraps the toy
climbing world (``ToyClimbEnv``: a marker climbs towards a goal line, reward 1 there) with
a behaviour policy that climbs with probability ``climb`` and otherwise steps down:
suboptimal, unlabeled play, as the paper's datasets are.

    vep collect runs/climb --plugin examples/extending/climb_suite.py --benchmark climb --frames 2000
    vep values runs/climb --gamma 0.95 --reset-on-reward
    vep pretrain --plugin examples/extending/climb_suite.py method=vep dataset=runs/climb run_dir=runs/climb_vep
    vep train --plugin examples/extending/climb_suite.py env=climb:2 encoder=runs/climb_vep/encoder run_dir=runs/climb_ppo
"""

from __future__ import annotations

import functools
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import torch

from vep_torchrl.collect.common import collect_tasks
from vep_torchrl.envs import ToyClimbEnv
from vep_torchrl.rl.ppo import serial_envs
from vep_torchrl.suite import Suite, register_suite

TASKS = ("0", "1", "2")
TRACK, MAX_STEPS, SIZE = 8, 16, 84  # rungs to the goal, steps before truncation, frame side


def task_name(name: str) -> str:
    """The canonical spelling of a task; refuses an unknown one, listing them."""
    if str(name) not in TASKS:
        raise ValueError(f"climb tasks are {list(TASKS)}, got {name!r}.")
    return str(name)


def make_env(task: str, env_kwargs: dict[str, Any], encoder) -> Any:
    """``num_envs -> env`` for ``vep train env=climb:<task>``: ``num_envs`` copies in a SerialEnv."""
    if encoder is not None:  # frames at the size the frozen encoder was pretrained on
        env_kwargs.setdefault("size", encoder.image_size)
    return functools.partial(serial_envs, functools.partial(ToyClimbEnv, int(task), **env_kwargs))


def climb_episodes(task: str, policy: dict[str, Any], env_kwargs: dict[str, Any],
                   seed: Sequence[int]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Finished episodes, forever: ``(pixels [T, 1, S, S] uint8, rewards [T], terminated)``,
    frame ``t`` the one seen before step ``t``; ``seed`` fixes every draw."""
    rng = np.random.default_rng(list(seed))
    env = ToyClimbEnv(int(task), **{"track": TRACK, "max_steps": MAX_STEPS, "size": SIZE, **env_kwargs})
    climb = float(policy.get("climb", 0.7))
    while True:
        td, frames, rewards = env.reset(), [], []
        while True:
            frames.append(td["pixels"])
            td = env.step(td.set("action", torch.tensor(int(rng.random() < climb))))["next"]
            rewards.append(float(td["reward"]))
            if td["done"].item():
                yield torch.stack(frames), torch.tensor(rewards, dtype=torch.float32), bool(td["terminated"].item())
                break


def collect_climb(path: str, tasks: Sequence[str], frames_per_task: int, *, policy: dict[str, Any] | None = None,
                  workers: int = 1, chunk_frames: int = 1000, seed: int = 0, resume: bool = False):
    """``vep collect --benchmark climb``: ``frames_per_task`` frames (whole episodes) of each task."""
    policy = {"kind": "climber", "climb": 0.7, **(policy or {})}
    if not 0.0 <= float(policy["climb"]) <= 1.0:
        raise ValueError(f"policy.climb is a probability, got {policy['climb']!r}.")
    return collect_tasks(path, [task_name(t) for t in tasks], frames_per_task, climb_episodes, env="ToyClimbEnv",
                         benchmark="climb", policy=policy, env_kwargs={}, workers=workers, chunk_frames=chunk_frames,
                         seed=seed, resume=resume)


CLIMB = register_suite(Suite(
    name="climb",
    description="the toy climbing world with a suboptimal climber's demonstrations (examples/extending)",
    tasks=TASKS,
    task_name=task_name,
    make_env=make_env,
    env_classes=lambda: [ToyClimbEnv],
    env_skip=frozenset({"task"}),
    env_defaults={"track": TRACK, "max_steps": MAX_STEPS},
    ppo_defaults={"num_envs": 4, "frames_per_batch": 512, "total_frames": 8192, "epochs": 4, "minibatch": 128,
                  "lr": 1e-3, "clip_value": None},
    collect=collect_climb,
    collect_defaults={"frames_per_task": 2000, "policy": {"kind": "climber"}},
    default_tasks=("0", "1"),
), replace=True)
