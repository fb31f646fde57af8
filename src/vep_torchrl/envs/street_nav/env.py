"""City navigation as a batched TorchRL environment and as registered gymnasium envs.

``StreetNavEnv("WallStreet", num_envs=8)`` steps eight :class:`StreetNav` episodes in one
city (``batch_size=[8]``), sharing one city and one panorama source (and its cache).
Observations: ``"pixels"`` (uint8 ``[N, 3, 84, 84]`` RGB) and ``"odometry"`` (float
``[N, 2]``); TorchRL's ``"_reset"`` mask resets finished episodes. In the PPO pipeline the
policy reads ``"odometry"`` next to ``"embedding_stack"`` (``PPOConfig.extra_keys``).

``gymnasium.make("vep/StreetNav-WallStreet-v0")`` (one id per city of
:data:`CITY_STYLES`) gives the same MDP as a single gymnasium env with ``"pixels"`` in
HWC layout, as gymnasium image envs have them.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import ClassVar

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from ..registration import register_family
from .city import CITY_STYLES, DEFAULT_DISPLACEMENT, City, make_city
from .render import FacadeRenderer, PanoramaSource
from .task import ACTIONS, StreetNav

__all__ = ["StreetNavEnv", "StreetNavGymEnv", "build_street_nav", "register_gym_envs"]


def build_street_nav(
    city: str | City,
    *,
    city_seed: int | None = None,
    displacement: Sequence[float] = DEFAULT_DISPLACEMENT,
    cache: int = 0,
    views: PanoramaSource | None = None,
    **task,
) -> StreetNav:
    """A :class:`StreetNav` for a named city (or a :class:`City`), rendered by
    :class:`FacadeRenderer` unless ``views`` is given; ``task`` holds its MDP arguments.

    Args:
        city: a city name (:data:`CITY_STYLES`) or a :class:`City`.
        city_seed: another street layout of the named city's look (see :func:`make_city`).
        displacement: metres (east, north) from the source to the goal of a named city.
        cache: panoramas the facade renderer keeps in memory (0: render each view).
        views: the panorama source (default: the city's :class:`FacadeRenderer`).
        **task: :class:`StreetNav`'s arguments (``start_radius``, ``milestones``,
            ``max_steps``, ...).

    Returns:
        The :class:`StreetNav`, before its first :meth:`~StreetNav.reset`.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.envs.street_nav import build_street_nav
        >>> nav = build_street_nav("WallStreet", max_steps=10)
        >>> len(nav.city), nav.max_steps, type(nav.views).__name__
        (638, 10, 'FacadeRenderer')
        >>> nav.reset(np.random.default_rng(0))
        >>> nav.pixels().shape, nav.pixels().dtype
        ((3, 84, 84), dtype('uint8'))
    """
    if not isinstance(city, City):
        city = make_city(city, seed=city_seed, displacement=displacement)
    if views is None:
        views = FacadeRenderer(city, cache=cache)
    return StreetNav(city, views, **task)


class StreetNavEnv(EnvBase):
    """``num_envs`` navigation episodes in one city, batched.

    Args:
        city: a city name (:data:`CITY_STYLES`) or a :class:`City` (e.g. read from
            StreetLearn data, then pass ``views``).
        num_envs: episodes stepped together.
        city_seed: another street layout of the named city's look.
        displacement: metres (east, north) from the source to the goal.
        start_radius, milestones, max_steps, goal_radius, forward_cone, odometry_scale:
            the MDP (:class:`StreetNav`; r = 5, L = 15, 700 steps by default).
        cache: panoramas kept in memory (0: render each view).
        views: the panorama source (default: the city's facade renderer).
        streetlearn: a StreetLearn LevelDB folder: navigate its real panoramas instead
            (``city`` then only names it; see :func:`read_streetlearn`).
        device: where the env's tensors live (default: CPU).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from vep_torchrl.envs import StreetNavEnv
        >>> env = StreetNavEnv("WallStreet", num_envs=2)
        >>> _ = env.set_seed(0)  # the episodes' starts and headings
        >>> check_env_specs(env)
        >>> _ = torch.manual_seed(0)  # the random actions of the rollout
        >>> rollout = env.rollout(3)
        >>> rollout.batch_size, rollout["pixels"].shape, rollout["pixels"].dtype
        (torch.Size([2, 3]), torch.Size([2, 3, 3, 84, 84]), torch.uint8)
        >>> rollout["odometry"].shape, rollout["next", "reward"].shape
        (torch.Size([2, 3, 2]), torch.Size([2, 3, 1]))
    """

    def __init__(
        self,
        city: str | City = "WallStreet",
        num_envs: int = 1,
        *,
        city_seed: int | None = None,
        displacement: Sequence[float] = DEFAULT_DISPLACEMENT,
        start_radius: int = 5,
        milestones: int = 15,
        max_steps: int = 700,
        goal_radius: float = 1.0,
        forward_cone: float = 30.0,
        odometry_scale: float = 100.0,
        cache: int = 0,
        views: PanoramaSource | None = None,
        streetlearn: str | None = None,
        device=None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        if streetlearn is not None:
            from .streetlearn import read_streetlearn

            city, views = read_streetlearn(streetlearn, name=city if isinstance(city, str) else None, displacement=displacement)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        task = dict(start_radius=start_radius, milestones=milestones, max_steps=max_steps, goal_radius=goal_radius,
                    forward_cone=forward_cone, odometry_scale=odometry_scale)
        first = build_street_nav(city, city_seed=city_seed, displacement=displacement, cache=cache, views=views, **task)
        self.navs = [first] + [StreetNav(first.city, first.views, **task) for _ in range(num_envs - 1)]
        self.city = first.city
        self.num_envs = int(num_envs)
        self._rngs = [np.random.default_rng([0, i]) for i in range(self.num_envs)]
        self._returns = np.zeros(self.num_envs, dtype=np.float32)
        n, dev = self.num_envs, self.device
        h, w = first.views.height, first.views.width
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(n, 3, h, w), dtype=torch.uint8, device=dev),
            odometry=Unbounded(shape=(n, 2), dtype=torch.float32, device=dev),
            episode_return=Unbounded(shape=(n, 1), dtype=torch.float32, device=dev),
            shape=(n,),
            device=dev,
        )
        self.action_spec = Categorical(len(ACTIONS), shape=(n,), device=dev)
        self.reward_spec = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=dev)

    def _observe(self) -> dict[str, torch.Tensor]:
        return {
            "pixels": torch.from_numpy(np.stack([nav.pixels() for nav in self.navs])),
            "odometry": torch.from_numpy(np.stack([nav.odometry() for nav in self.navs])),
            "episode_return": torch.from_numpy(self._returns.copy()).reshape(self.num_envs, 1),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        mask = np.ones(self.num_envs, dtype=bool) if mask is None else mask.reshape(self.num_envs).cpu().numpy()
        for i in np.flatnonzero(mask):
            self.navs[i].reset(self._rngs[i])
            self._returns[i] = 0.0
        done = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        out = {**self._observe(), "done": done, "terminated": done.clone(), "truncated": done.clone()}
        return TensorDict(out, batch_size=self.batch_size).to(self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get("action").reshape(self.num_envs).tolist()
        results = np.asarray([nav.step(int(a)) for nav, a in zip(self.navs, actions, strict=True)], dtype=np.float32)
        self._returns += results[:, 0]
        term = torch.from_numpy(results[:, 1] > 0).reshape(self.num_envs, 1)
        trunc = torch.from_numpy(results[:, 2] > 0).reshape(self.num_envs, 1)
        out = {
            **self._observe(),
            "reward": torch.from_numpy(results[:, :1].copy()),
            "done": term | trunc,
            "terminated": term,
            "truncated": trunc,
        }
        return TensorDict(out, batch_size=self.batch_size).to(self.device)

    def _set_seed(self, seed: int | None) -> None:
        # env i draws its starts from its own stream; TorchRL may hand 64-bit or negative seeds
        base = 0 if seed is None else int(seed) % 2**63
        self._rngs = [np.random.default_rng([base, i]) for i in range(self.num_envs)]

    def __repr__(self) -> str:
        return f"{type(self).__name__}(city={self.city.name!r}, num_envs={self.num_envs})"


class StreetNavGymEnv(gym.Env):
    """One navigation episode as a gymnasium env (``render_mode="rgb_array"`` returns the view).

    Observations: ``"pixels"`` (uint8 ``[84, 84, 3]``, HWC) and ``"odometry"`` (float32
    ``[2]``); actions ``Discrete(5)``; ``info`` holds the ``"node"`` (and, after a step,
    the ``"distance"`` to the goal in metres). Registered as ``vep/StreetNav-<City>-v0``.

    Args:
        city: a city name (:data:`CITY_STYLES`) or a :class:`City`.
        render_mode: ``"rgb_array"`` or ``None``.
        **kwargs: :func:`build_street_nav`'s (``city_seed``, ``cache``, the MDP's
            ``max_steps``, ...).

    Examples:
        >>> import gymnasium as gym
        >>> import vep_torchrl  # registers the vep/* ids
        >>> env = gym.make("vep/StreetNav-WallStreet-v0")
        >>> obs, info = env.reset(seed=0)
        >>> obs["pixels"].shape, obs["odometry"].shape, env.action_space
        ((84, 84, 3), (2,), Discrete(5))
        >>> obs, reward, terminated, truncated, info = env.step(1)  # turn +10 degrees
        >>> reward, terminated, truncated, sorted(info)
        (0.0, False, False, ['distance', 'node'])
        >>> env.close()
        >>> from vep_torchrl.envs import StreetNavGymEnv
        >>> small = StreetNavGymEnv("CMU", render_mode="rgb_array", max_steps=5)
        >>> _ = small.reset(seed=0)
        >>> small.render().shape
        (84, 84, 3)
    """

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"]}

    def __init__(self, city: str | City = "WallStreet", render_mode: str | None = None, **kwargs):
        self.nav = build_street_nav(city, **kwargs)
        self.render_mode = render_mode
        h, w = self.nav.views.height, self.nav.views.width
        self.observation_space = gym.spaces.Dict(
            {
                "pixels": gym.spaces.Box(0, 255, (h, w, 3), dtype=np.uint8),
                "odometry": gym.spaces.Box(-np.inf, np.inf, (2,), dtype=np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(len(ACTIONS))

    def _obs(self) -> dict[str, np.ndarray]:
        return {"pixels": self.nav.pixels().transpose(1, 2, 0), "odometry": self.nav.odometry()}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.nav.reset(self.np_random)
        return self._obs(), {"node": self.nav.node}

    def step(self, action):
        reward, terminated, truncated = self.nav.step(int(action))
        return self._obs(), reward, terminated, truncated, {"node": self.nav.node, "distance": float(self.nav.distance[self.nav.node])}

    def render(self):
        return self.nav.pixels().transpose(1, 2, 0)


def register_gym_envs() -> list[str]:
    """Register ``vep/StreetNav-<City>-v0`` for every named city; returns the ids.

    Importing :mod:`vep_torchrl.envs.street_nav` calls it (``GYM_IDS``); ids already
    registered are kept, so calling it again is harmless.

    Returns:
        The six ids, in :data:`CITY_STYLES`' order.

    Examples:
        >>> import gymnasium as gym
        >>> from vep_torchrl.envs.street_nav import register_gym_envs
        >>> ids = register_gym_envs()
        >>> ids[:2], len(ids)
        (['vep/StreetNav-WallStreet-v0', 'vep/StreetNav-UnionSquare-v0'], 6)
        >>> register_gym_envs() == ids, all(env_id in gym.registry for env_id in ids)
        (True, True)
    """
    return register_family(StreetNavGymEnv, "StreetNav", CITY_STYLES, "city")
