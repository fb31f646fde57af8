"""The ant maze as a batched TorchRL environment and as registered gymnasium envs.

``AntMazeEnv("medium7x7a", num_envs=8)`` steps eight :class:`AntMaze` episodes of one maze in
this process (``batch_size=[8]``), sharing one compiled model and one renderer;
:class:`AntBatchEnv` is what it shares with the go-to-target task
(:class:`~vep_torchrl.envs.ant_goto.AntGoToEnv`). ``gymnasium.make("vep/AntMaze-<maze>-v0")``
(one id per maze of :data:`MAZES`, :class:`AntMazeGymEnv`) gives one episode as a gymnasium
env with ``"pixels"`` in HWC layout, as gymnasium image envs have them.
"""

from __future__ import annotations

from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..registration import register_family
from .camera import CAMERAS, IMAGE_SIZE
from .maze import MAZES
from .sim import NUM_ACTIONS, STATE_SIZE, AntMaze, _fold_seed

__all__ = ["AntBatchEnv", "AntMazeEnv", "AntMazeGymEnv", "register_gym_envs"]


class AntBatchEnv(EnvBase):
    """The TorchRL pieces every batch of :class:`AntMaze` episodes shares: ``num_envs`` ants of
    one maze in this process (one compiled model and renderer), one seeded generator per env,
    the 8 bounded torques as actions, done/terminated/truncated flags, partial resets and
    closing. Subclasses set ``observation_spec`` and define ``_reset`` and ``_step``.

    Args:
        maze: one of :data:`MAZES`.
        num_envs: the ants in the batch (``batch_size=[num_envs]``).
        device: the device of the output TensorDicts.
        kwargs: :class:`AntMaze`'s (all the batch's ants are built alike).

    Examples:
        >>> import torch
        >>> from vep_torchrl.envs.ant_maze import AntBatchEnv, AntMazeEnv
        >>> env = AntMazeEnv("empty7x7", num_envs=2, render=False)  # a subclass
        >>> isinstance(env, AntBatchEnv), env.batch_size, env.action_spec.shape
        (True, torch.Size([2]), torch.Size([2, 8]))
        >>> env.ants[1].model is env.ants[0].model  # one compiled model for the batch
        True
        >>> td = env.reset()
        >>> td = env.step(td.set("action", torch.zeros(2, 8)))
        >>> td["next", "reward"].shape, td["next", "done"].tolist()
        (torch.Size([2, 1]), [[False], [False]])
        >>> env.close()
    """

    def __init__(self, maze: str, num_envs: int, *, device=None, **kwargs):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        first = AntMaze(maze, **kwargs)
        self.ants = [first] + [AntMaze(maze, share=first, **kwargs) for _ in range(num_envs - 1)]
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = int(num_envs)
        self._rngs = [np.random.default_rng([0, i]) for i in range(self.num_envs)]
        self._returns = np.zeros(self.num_envs, dtype=np.float32)
        n, dev = self.num_envs, self.device
        self.action_spec = Bounded(torch.as_tensor(first.action_low, dtype=torch.float32).expand(n, NUM_ACTIONS),
                                   torch.as_tensor(first.action_high, dtype=torch.float32).expand(n, NUM_ACTIONS),
                                   shape=(n, NUM_ACTIONS), dtype=torch.float32, device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag.clone(), terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=dev)

    def _to_reset(self, tensordict: TensorDictBase | None) -> np.ndarray:
        """The indices of the envs a reset applies to (all, or those of its ``"_reset"`` mask)."""
        mask = None if tensordict is None else tensordict.get("_reset", None)
        return np.arange(self.num_envs) if mask is None else np.flatnonzero(mask.reshape(self.num_envs).cpu().numpy())

    def _actions(self, tensordict: TensorDictBase) -> np.ndarray:
        return tensordict.get("action").reshape(self.num_envs, NUM_ACTIONS).cpu().numpy()

    def _out(self, observation: dict[str, torch.Tensor], reward=None, terminated=None, truncated=None) -> TensorDictBase:
        """The env's output TensorDict: ``observation`` and, after a step, the float reward and
        the bool flags per env (numpy ``[N]``); after a reset, all flags False."""
        n = self.num_envs
        if reward is None:
            terminated = truncated = np.zeros(n, dtype=bool)
        term, trunc = torch.from_numpy(terminated).reshape(n, 1), torch.from_numpy(truncated).reshape(n, 1)
        out = {**observation, "done": term | trunc, "terminated": term, "truncated": trunc}
        if reward is not None:
            out["reward"] = torch.from_numpy(np.asarray(reward, dtype=np.float32)).reshape(n, 1)
        return TensorDict(out, batch_size=self.batch_size).to(self.device)

    def _set_seed(self, seed: int | None) -> None:
        base = 0 if seed is None else _fold_seed(seed)
        self._rngs = [np.random.default_rng([base, i]) for i in range(self.num_envs)]

    def close(self, *, raise_if_closed: bool = True) -> None:
        for a in reversed(getattr(self, "ants", [])):  # the first owns the shared renderer
            a.close()
        super().close(raise_if_closed=raise_if_closed)


class AntMazeEnv(AntBatchEnv):
    """``num_envs`` :class:`AntMaze` episodes of one maze in this process, batched
    (``batch_size=[num_envs]``).

    Observations: ``"pixels"`` (uint8 ``[N, 9, 64, 64]``, absent with ``render=False``),
    ``"state"`` (float32 ``[N, 33]``, :data:`STATE_LAYOUT`), ``"distance"`` (geodesic metres),
    ``"episode_return"`` (float32 ``[N, 1]``) and ``"success"`` (bool ``[N, 1]``, the goal was
    reached this step: the dataset's reward-1 frame). Actions: float ``[N, 8]`` in [-1, 1].
    All copies share ``seed``, so with ``start_goal="fixed"`` they run the same task;
    :meth:`set_seed` seeds the per-env generators that ``start_goal="random"`` draws from.
    ``kwargs`` are :class:`AntMaze`'s.

    Args:
        maze: one of :data:`MAZES`.
        num_envs: the ants in the batch.
        render: False leaves ``"pixels"`` out (no renderer, faster).
        device: the device of the output TensorDicts.
        kwargs: :class:`AntMaze`'s (``seed``, ``start_goal``, ``style``, ``max_steps``, ...).

    Examples:
        >>> import torch
        >>> from vep_torchrl.envs.ant_maze import AntMazeEnv
        >>> env = AntMazeEnv("empty7x7", num_envs=1, max_steps=2)
        >>> _ = env.set_seed(0)
        >>> _ = torch.manual_seed(0)  # rollout without a policy draws random actions
        >>> td = env.rollout(2)
        >>> td["next", "pixels"].shape, td["next", "pixels"].dtype, td["next", "state"].shape
        (torch.Size([1, 2, 9, 64, 64]), torch.uint8, torch.Size([1, 2, 33]))
        >>> td["next", "truncated"].squeeze(-1).tolist()  # max_steps=2
        [[False, True]]
        >>> torch.allclose(td["next", "episode_return"][:, -1], td["next", "reward"].sum(1))
        True
        >>> env.close()
    """

    def __init__(self, maze: str = "empty7x7", num_envs: int = 1, *, render: bool = True, device=None, **kwargs):
        super().__init__(maze, num_envs, device=device, render=render, **kwargs)
        self.with_pixels = bool(render)
        n, dev = self.num_envs, self.device
        column = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        obs = dict(state=Unbounded(shape=(n, STATE_SIZE), dtype=torch.float32, device=dev), distance=column.clone(),
                   episode_return=column.clone(), success=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev))
        if render:
            obs["pixels"] = Bounded(0, 255, shape=(n, 3 * len(CAMERAS), IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8,
                                    device=dev)
        self.observation_spec = Composite(**obs, shape=(n,), device=dev)

    def _observe(self) -> dict[str, torch.Tensor]:
        n = self.num_envs
        out = {
            "state": torch.from_numpy(np.stack([a.state() for a in self.ants])),
            "distance": torch.tensor([a.distance() for a in self.ants], dtype=torch.float32).reshape(n, 1),
            "episode_return": torch.from_numpy(self._returns.copy()).reshape(n, 1),
            "success": torch.tensor([a.goal_reached for a in self.ants], dtype=torch.bool).reshape(n, 1),
        }
        if self.with_pixels:
            out["pixels"] = torch.from_numpy(np.stack([a.pixels() for a in self.ants]))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        for i in self._to_reset(tensordict):
            self.ants[i].reset(self._rngs[i])
            self._returns[i] = 0.0
        return self._out(self._observe())

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        results = np.asarray([a.step(act) for a, act in zip(self.ants, self._actions(tensordict), strict=True)], dtype=np.float64)
        self._returns += results[:, 0].astype(np.float32)
        return self._out(self._observe(), results[:, 0], results[:, 1] > 0, results[:, 2] > 0)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.ants[0]!r}, num_envs={self.num_envs}, render={self.with_pixels})"


# --------------------------------------------------------------------------- gymnasium


class AntMazeGymEnv(gym.Env):
    """One :class:`AntMaze` episode as a gymnasium env; ``"pixels"`` is HWC (``[64, 64, 9]``), as
    gymnasium image envs have it; ``render_mode="rgb_array"`` gives the three views side by side.

    ``gymnasium.make("vep/AntMaze-<maze>-v0")`` builds one (:func:`register_gym_envs`); ``info``
    holds ``"distance"`` (geodesic metres to the goal) and ``"success"``.

    Args:
        maze: one of :data:`MAZES`.
        render_mode: None or ``"rgb_array"``.
        kwargs: :class:`AntMaze`'s (``render=False`` leaves ``"pixels"`` out).

    Examples:
        >>> import gymnasium as gym
        >>> import numpy as np
        >>> from vep_torchrl.envs.ant_maze import AntMazeGymEnv
        >>> env = gym.make("vep/AntMaze-easy7x7a-v0", render_mode="rgb_array", max_steps=2)
        >>> isinstance(env.unwrapped, AntMazeGymEnv), env.unwrapped.ant.maze
        (True, 'easy7x7a')
        >>> obs, info = env.reset(seed=0)
        >>> obs["pixels"].shape, obs["state"].shape, sorted(info)
        ((64, 64, 9), (33,), ['distance', 'success'])
        >>> obs, reward, terminated, truncated, info = env.step(np.zeros(8, dtype=np.float32))
        >>> terminated, truncated, env.render().shape
        (False, False, (64, 192, 3))
        >>> env.step(np.zeros(8, dtype=np.float32))[2:4]  # max_steps=2: truncated
        (False, True)
        >>> env.close()
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 20}

    def __init__(self, maze: str = "empty7x7", render_mode: str | None = None, **kwargs):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array'; got {render_mode!r}.")
        self.ant = AntMaze(maze, **kwargs)
        self.render_mode = render_mode
        spaces = {"state": gym.spaces.Box(-np.inf, np.inf, (STATE_SIZE,), dtype=np.float32)}
        if self.ant.renderer is not None:
            spaces["pixels"] = gym.spaces.Box(0, 255, (IMAGE_SIZE, IMAGE_SIZE, 3 * len(CAMERAS)), dtype=np.uint8)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(self.ant.action_low.astype(np.float32),
                                           self.ant.action_high.astype(np.float32), dtype=np.float32)

    def _obs(self) -> dict[str, np.ndarray]:
        obs = {"state": self.ant.state()}
        if self.ant.renderer is not None:
            obs["pixels"] = self.ant.pixels().transpose(1, 2, 0)
        return obs

    def _info(self) -> dict:
        return {"distance": self.ant.distance(), "success": self.ant.goal_reached}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.ant.reset(self.np_random)
        return self._obs(), self._info()

    def step(self, action):
        reward, terminated, truncated = self.ant.step(action)
        return self._obs(), reward, terminated, truncated, self._info()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        pix = self.ant.pixels()
        return np.concatenate([pix[3 * i:3 * i + 3].transpose(1, 2, 0) for i in range(len(CAMERAS))], axis=1)

    def close(self):
        self.ant.close()


def register_gym_envs() -> list[str]:
    """Register ``vep/AntMaze-<maze>-v0`` for the seven mazes; returns the ids.

    Importing :mod:`vep_torchrl` (and this package) already does; ids already registered are
    kept, so calling it again is harmless.

    Returns:
        the seven ids, in the order of :data:`MAZES`.

    Examples:
        >>> import gymnasium as gym
        >>> from vep_torchrl.envs.ant_maze import register_gym_envs
        >>> ids = register_gym_envs()
        >>> len(ids), ids[0]
        (7, 'vep/AntMaze-empty7x7-v0')
        >>> register_gym_envs() == ids, all(i in gym.registry for i in ids)  # twice is harmless
        (True, True)
        >>> gym.spec("vep/AntMaze-medium7x7a-v0").kwargs
        {'maze': 'medium7x7a'}
    """
    return register_family(AntMazeGymEnv, "AntMaze", MAZES, "maze")
