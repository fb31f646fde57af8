"""The toy climbing task as a TorchRL environment: the toy dataset's world, playable.

A marker climbs a track (action 1: up, 0: down) towards a goal line; reaching it gives
reward 1 and ends the episode, ``max_steps`` truncates it. Frames are drawn by
:func:`~vep_torchrl.data.toy.render_toy_frames`, so an encoder pretrained on
``make_toy_dataset`` sees the same pictures here. Fast and dependency-free: the RL tests and
the smoke runs use it where an Atari game would take CPU-hours.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..data.toy import render_toy_frames

__all__ = ["ToyClimbEnv"]


class ToyClimbEnv(EnvBase):
    """One toy task (``task`` picks the background, brightness and marker of the dataset's task).

    An unbatched env (``batch_size=[]``). Observations: ``"pixels"`` (uint8
    ``[1, size, size]``, the frames of ``make_toy_dataset``) and ``"height"`` (int64 ``[1]``,
    the marker's rung). Actions: 0 (down) and 1 (up). Reward 1 when the marker reaches the
    goal line (terminated), 0 otherwise.

    Args:
        task: the dataset task whose look the env takes.
        track: rungs from the bottom to the goal line.
        max_steps: steps that truncate an episode.
        size: the frames' side in pixels (at least 16).
        device: where the env's tensors live (default: CPU).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from vep_torchrl.envs import ToyClimbEnv
        >>> env = ToyClimbEnv(task=0, track=2, max_steps=5)
        >>> check_env_specs(env)
        >>> _ = torch.manual_seed(0)  # the random actions of the rollout
        >>> rollout = env.rollout(3)
        >>> rollout.batch_size, rollout["pixels"].shape, rollout["pixels"].dtype
        (torch.Size([3]), torch.Size([3, 1, 36, 36]), torch.uint8)

        Always climbing reaches the goal line in ``track`` steps:

        >>> climb = env.rollout(5, lambda td: td.set("action", torch.tensor(1)))
        >>> climb["next", "height"].squeeze(-1).tolist(), climb["next", "reward"].squeeze(-1).tolist()
        ([1, 2], [0.0, 1.0])
        >>> climb["next", "terminated"].squeeze(-1).tolist()
        [False, True]
    """

    def __init__(self, task: int = 0, *, track: int = 8, max_steps: int = 40, size: int = 36, device=None):
        super().__init__(device=device, batch_size=torch.Size([]))
        if track < 1 or max_steps < 1 or size < 16:
            raise ValueError(f"track and max_steps must be >= 1 and size >= 16, got {track}, {max_steps}, {size}.")
        self.task, self.track, self.max_steps, self.size = int(task), int(track), int(max_steps), int(size)
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(1, size, size), dtype=torch.uint8, device=self.device),
            height=Unbounded(shape=(1,), dtype=torch.int64, device=self.device),
        )
        self.action_spec = Categorical(2, shape=(), device=self.device)
        self.reward_spec = Unbounded(shape=(1,), device=self.device)
        flag = Categorical(2, shape=(1,), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), device=self.device)
        self._height = 0
        self._steps = 0

    def _observation(self) -> dict:
        height = torch.tensor([self._height], device=self.device)
        return {"pixels": render_toy_frames(height, self.task, self.size, self.track)[0].to(self.device), "height": height}

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._height, self._steps = 0, 0
        done = torch.zeros(1, dtype=torch.bool, device=self.device)
        return TensorDict({**self._observation(), "done": done, "terminated": done.clone(), "truncated": done.clone()}, device=self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        up = int(tensordict.get("action")) == 1
        self._height = max(0, self._height + (1 if up else -1))
        self._steps += 1
        terminated = self._height >= self.track
        truncated = not terminated and self._steps >= self.max_steps
        flag = lambda b: torch.tensor([b], device=self.device)  # noqa: E731
        return TensorDict(
            {
                **self._observation(),
                "reward": torch.tensor([float(terminated)], device=self.device),
                "done": flag(terminated or truncated),
                "terminated": flag(terminated),
                "truncated": flag(truncated),
            },
            device=self.device,
        )

    def _set_seed(self, seed: int | None) -> None:
        # deterministic dynamics; the seed only matters for the policy's exploration
        return None
