"""The Atari shooter suite as a batched TorchRL environment over ale-py's ``AtariVectorEnv``.

The paper transfers between shooting games that share one action space: NOOP, FIRE, RIGHT,
LEFT, RIGHTFIRE, LEFTFIRE (docs/reference.md, Atari). Each game maps these six actions to
indices of its own minimal action set; Assault shoots with UP, so its "FIRE" is UP.

ale-py's C++ vector env does the preprocessing (frame skip 4 with max-pooling, 84x84
grayscale, up to 30 no-op starts) on its own threads, with no opencv and no torchvision,
and is the fastest way to step several games on a CPU. TorchRL resets finished envs itself
(the ``"_reset"`` mask, an explicit partial reset that replaces ale-py's next-step
auto-reset), so the terminal frame of every episode stays in the rollout.

Training rewards may be clipped to their sign (``reward_clipping``); the unclipped reward
and the running raw episode return are always observed as ``"raw_reward"`` and
``"episode_return"``, so learning curves report game scores.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

__all__ = ["SHOOTER_ACTIONS", "SHOOTER_GAMES", "AtariShooterEnv", "ShooterGame", "shooter_game"]

SHOOTER_ACTIONS = ("NOOP", "FIRE", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE")


@dataclass(frozen=True)
class ShooterGame:
    """One game of the suite: its ROM, where the six shared actions sit in its minimal action
    set, the authors' split and the score used to normalise returns (docs/reference.md, Atari
    and Reference scores).

    Args:
        name: the game's name, as in ``ALE/<name>-v5`` (its ROM, :attr:`rom`, is the
            snake-case name).
        actions: for each of the six shared actions (:data:`SHOOTER_ACTIONS`), its index in
            the game's minimal action set.
        split: ``"train"`` (pretraining sources), ``"test"`` (transfer targets) or ``"extra"``.
        reference_score: the score that normalises returns (``None``: no reference).

    Examples:
        >>> from vep_torchrl.envs import SHOOTER_GAMES, ShooterGame
        >>> game = SHOOTER_GAMES["SpaceInvaders"]
        >>> game.rom, game.split, game.reference_score
        ('space_invaders', 'train', 500.0)
        >>> SHOOTER_GAMES["Assault"].actions  # Assault shoots with UP: its "FIRE" is index 2
        (0, 2, 3, 4, 5, 6)
        >>> ShooterGame("NameThisGame", (0, 1, 2, 3, 4, 5), "train").rom
        'name_this_game'
    """

    name: str
    actions: tuple[int, ...]
    split: str  # "train" (pretraining sources), "test" (transfer targets) or "extra"
    reference_score: float | None = None

    @property
    def rom(self) -> str:
        return re.sub(r"(?<!^)(?=[A-Z])", "_", self.name).lower()


SHOOTER_GAMES: dict[str, ShooterGame] = {
    g.name: g
    for g in (
        ShooterGame("AirRaid", (0, 1, 2, 3, 4, 5), "train", 8000.0),
        ShooterGame("Carnival", (0, 1, 2, 3, 4, 5), "train", 4384.0),
        ShooterGame("DemonAttack", (0, 1, 2, 3, 4, 5), "train", 415.0),
        ShooterGame("NameThisGame", (0, 1, 2, 3, 4, 5), "train", 6000.0),
        ShooterGame("SpaceInvaders", (0, 1, 2, 3, 4, 5), "train", 500.0),
        ShooterGame("Assault", (0, 2, 3, 4, 5, 6), "test", 883.0),
        ShooterGame("BeamRider", (0, 1, 3, 4, 7, 8), "test", 1400.0),
        ShooterGame("Phoenix", (0, 1, 2, 3, 5, 6), "test", 4900.0),
        ShooterGame("Riverraid", (0, 1, 3, 4, 11, 12), "test", 8400.0),
        ShooterGame("Galaxian", (0, 1, 2, 3, 4, 5), "extra", None),
    )
}


def shooter_game(name: str) -> ShooterGame:
    """The suite's entry for ``name`` (``"SpaceInvaders"``; ``"ALE/SpaceInvaders-v5"`` and
    ``"space_invaders"`` are accepted too).

    Args:
        name: a game of :data:`SHOOTER_GAMES`, as a suite name, a gymnasium id or a ROM name.

    Returns:
        The game's :class:`ShooterGame`; a name outside the suite is a ``ValueError`` that
        lists the games.

    Examples:
        >>> from vep_torchrl.envs import SHOOTER_GAMES, shooter_game
        >>> shooter_game("ALE/SpaceInvaders-v5").name
        'SpaceInvaders'
        >>> shooter_game("space_invaders") is SHOOTER_GAMES["SpaceInvaders"]
        True
        >>> shooter_game("Pong")
        Traceback (most recent call last):
        ...
        ValueError: 'Pong' is not in the Atari shooter suite; the games are AirRaid, ...
    """
    key = re.sub(r"^ALE/|-v\d+$|NoFrameskip", "", name).replace("_", "").lower()
    for game in SHOOTER_GAMES.values():
        if game.name.lower() == key:
            return game
    raise ValueError(
        f"{name!r} is not in the Atari shooter suite; the games are {', '.join(SHOOTER_GAMES)} "
        "(each shares the six actions NOOP, FIRE, RIGHT, LEFT, RIGHTFIRE, LEFTFIRE)."
    )


class AtariShooterEnv(EnvBase):
    """``num_envs`` copies of one shooter game, batched (``batch_size=[num_envs]``).

    Observations: ``"pixels"`` (uint8 ``[num_envs, 1, image_size, image_size]``),
    ``"raw_reward"`` and ``"episode_return"`` (float ``[num_envs, 1]``, unclipped) and
    ``"lives"``. Actions: the six shared actions (``SHOOTER_ACTIONS``).

    Args:
        game: a suite game (see :data:`SHOOTER_GAMES`).
        num_envs: how many copies step together on ale-py's threads.
        sticky_actions: ALE's repeat-action probability; 0 as in the authors' v4 setup
            (``ALE/<G>-v5`` uses 0.25).
        reward_clipping: ``"reward"`` becomes the sign of the game reward.
        frame_skip, noop_max, image_size, max_episode_frames: ALE preprocessing; the
            defaults are the standard ones (4, 30, 84, 108000 emulator frames).
        episodic_life: a lost life ends the *training* episode (``"terminated"``, so the
            value is not bootstrapped across it) while the game plays on, as DeepMind's
            ``EpisodicLifeEnv`` (what RLlib, CleanRL and TorchRL's PPO examples train with);
            ``"game_over"`` marks the game's own end, where ``"episode_return"`` is the
            whole game's score. ale-py's own ``episodic_life`` restarts the game at each
            lost life instead, so it is not used.
        use_fire_reset: press FIRE after each reset (off: the shared action space has FIRE).
        num_threads: ale-py worker threads (0: one per env, at most this process's torch
            threads, ``torch.get_num_threads()``: the CPUs a job was given, see
            :mod:`vep_torchrl.jobs`, not the machine's, which parallel jobs share).
        device: where the env's tensors live (default: CPU).

    Examples:
        >>> import torch
        >>> from torchrl.envs.utils import check_env_specs
        >>> from vep_torchrl.envs import AtariShooterEnv
        >>> env = AtariShooterEnv("SpaceInvaders", num_envs=2, reward_clipping=True)
        >>> _ = env.set_seed(0)  # env i starts from seed + i at the next reset
        >>> check_env_specs(env)
        >>> _ = torch.manual_seed(0)  # the random actions of the rollout
        >>> rollout = env.rollout(3)
        >>> rollout.batch_size, rollout["pixels"].shape, rollout["pixels"].dtype
        (torch.Size([2, 3]), torch.Size([2, 3, 1, 84, 84]), torch.uint8)
        >>> rollout["next", "reward"].shape, rollout["next", "episode_return"].shape
        (torch.Size([2, 3, 1]), torch.Size([2, 3, 1]))
        >>> env.close()
    """

    def __init__(
        self,
        game: str,
        num_envs: int = 1,
        *,
        sticky_actions: float = 0.0,
        reward_clipping: bool = False,
        frame_skip: int = 4,
        noop_max: int = 30,
        image_size: int = 84,
        max_episode_frames: int = 108_000,
        episodic_life: bool = False,
        use_fire_reset: bool = False,
        num_threads: int = 0,
        device=None,
    ):
        from ale_py.vector_env import AtariVectorEnv, AutoresetMode

        self.game = shooter_game(game)
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}.")
        if not 0.0 <= sticky_actions < 1.0:
            raise ValueError(f"sticky_actions is a probability in [0, 1), got {sticky_actions}.")
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.num_envs = int(num_envs)
        self.reward_clipping = bool(reward_clipping)
        self._ale = AtariVectorEnv(
            self.game.rom,
            self.num_envs,
            num_threads=min(num_threads or torch.get_num_threads(), self.num_envs),
            repeat_action_probability=float(sticky_actions),
            autoreset_mode=AutoresetMode.NEXT_STEP,  # pre-empted by TorchRL's partial resets
            img_height=image_size,
            img_width=image_size,
            grayscale=True,
            stack_num=1,  # the encoder embeds one frame; CatFrames stacks embeddings
            frameskip=frame_skip,
            noop_max=noop_max,
            max_num_frames_per_episode=max_episode_frames,
            episodic_life=False,  # lives are handled here (docstring): ale-py's restarts the game
            reward_clipping=False,  # clipped here, so that the raw reward stays observable
            use_fire_reset=use_fire_reset,
        )
        self._actions = np.asarray(self.game.actions, dtype=np.int32)
        self._returns = np.zeros(self.num_envs, dtype=np.float32)
        self.episodic_life = bool(episodic_life)
        # per env: the last observation and lives, and whether its last "done" was a lost life
        # only (then a reset continues the game from that observation)
        self._obs: np.ndarray | None = None
        self._lives = np.zeros(self.num_envs, dtype=np.int64)
        self._life_lost = np.zeros(self.num_envs, dtype=bool)
        self._seed: int | None = None
        self._started = False
        n, dev = self.num_envs, self.device
        scalar = Unbounded(shape=(n, 1), dtype=torch.float32, device=dev)
        self.observation_spec = Composite(
            pixels=Bounded(0, 255, shape=(n, 1, image_size, image_size), dtype=torch.uint8, device=dev),
            raw_reward=scalar.clone(),
            episode_return=scalar.clone(),
            lives=Unbounded(shape=(n, 1), dtype=torch.int64, device=dev),
            game_over=Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev),
            shape=(n,),
            device=dev,
        )
        self.action_spec = Categorical(len(SHOOTER_ACTIONS), shape=(n,), device=dev)
        self.reward_spec = scalar.clone()
        flag = Categorical(2, shape=(n, 1), dtype=torch.bool, device=dev)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=(n,), device=dev)

    def _out(self, obs: np.ndarray, info: dict, raw: np.ndarray) -> dict[str, torch.Tensor]:
        # copies: ale-py reuses its buffers and self._returns changes in place
        column = lambda a, dtype: torch.tensor(np.asarray(a), dtype=dtype).reshape(self.num_envs, 1)  # noqa: E731
        return {
            "pixels": torch.from_numpy(np.array(obs, dtype=np.uint8, copy=True)),
            "raw_reward": column(raw, torch.float32),
            "episode_return": column(self._returns, torch.float32),
            "lives": column(info["lives"], torch.int64),
        }

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None or not self._started:
            mask = np.ones(self.num_envs, dtype=bool)
        else:
            mask = mask.reshape(self.num_envs).cpu().numpy().astype(bool)
        if self._started:
            mask = mask & ~self._life_lost  # a lost life only: the game plays on from its last frame
        self._life_lost[:] = False
        seed = None
        if self._seed is not None:
            seed, self._seed = np.arange(self._seed, self._seed + int(mask.sum())), None
        if mask.any() or not self._started:
            obs, info = self._ale.reset(seed=seed, options={"reset_mask": mask} if self._started else None)
            obs = np.array(obs, dtype=np.uint8, copy=True)
            if self._obs is not None:
                obs[~mask] = self._obs[~mask]
            self._obs = obs
            self._lives[mask] = np.asarray(info["lives"])[mask]
        self._started = True
        self._returns[mask] = 0.0
        done = torch.zeros(self.num_envs, 1, dtype=torch.bool)
        out = {**self._out(self._obs, {"lives": self._lives}, np.zeros(self.num_envs, np.float32)), "done": done,
               "terminated": done.clone(), "truncated": done.clone(), "game_over": done.clone()}
        return TensorDict(out, batch_size=self.batch_size).to(self.device)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action").reshape(self.num_envs).cpu().numpy()
        obs, reward, terminated, truncated, info = self._ale.step(self._actions[action])
        raw = np.asarray(reward, dtype=np.float32)
        self._returns += raw
        train_reward = np.sign(raw) if self.reward_clipping else raw
        self._obs = np.array(obs, dtype=np.uint8, copy=True)
        lives = np.asarray(info["lives"], dtype=np.int64)
        over = np.asarray(terminated, dtype=bool) | np.asarray(truncated, dtype=bool)
        self._life_lost = (lives < self._lives) & ~over if self.episodic_life else np.zeros(self.num_envs, dtype=bool)
        self._lives = lives
        term = torch.tensor(np.asarray(terminated, dtype=bool) | self._life_lost).reshape(self.num_envs, 1)
        trunc = torch.tensor(np.asarray(truncated, dtype=bool)).reshape(self.num_envs, 1) & ~term
        out = {
            **self._out(self._obs, info, raw),
            "reward": torch.tensor(train_reward, dtype=torch.float32).reshape(self.num_envs, 1),
            "done": term | trunc,
            "terminated": term,
            "truncated": trunc,
            "game_over": torch.tensor(over).reshape(self.num_envs, 1),
        }
        return TensorDict(out, batch_size=self.batch_size).to(self.device)

    def _set_seed(self, seed: int | None) -> None:
        # applied at the next reset: env i starts from seed + i. ALE seeds are 32-bit ints,
        # while TorchRL's batched envs and collectors derive 64-bit seeds: fold them in.
        self._seed = None if seed is None else int(seed) % (2**31 - self.num_envs)

    def close(self, *, raise_if_closed: bool = True) -> None:
        if getattr(self, "_ale", None) is not None:
            self._ale.close()
            self._ale = None
        super().close(raise_if_closed=raise_if_closed)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(game={self.game.name!r}, num_envs={self.num_envs}, reward_clipping={self.reward_clipping})"
