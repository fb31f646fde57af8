"""Behaviour policies: who plays the demonstrations of an Atari shooter.

Behaviour policies act on the six shared actions:

- ``{"kind": "random"}``: uniform;
- ``{"kind": "sticky", "repeat": 0.8}``: repeat the previous action with that
  probability, else draw uniformly (longer moves, as a human-like random player);
- ``{"kind": "epsilon_greedy", "run": DIR, "epsilon": 0.1}``: the most likely action of a
  trained ``vep train`` agent, a uniform one with probability epsilon;
- ``{"kind": "softmax", "run": DIR, "temperature": 1.0}``: the agent's action
  distribution, its logits divided by the temperature;
- both take ``"checkpoint": FRAMES`` (a kept snapshot of the run, e.g. a weaker early one;
  default the newest) and ``"device"`` (where the agent acts: ``auto``, the default, ``cpu``,
  ``cuda``, ``cuda:N`` or ``mps``, whatever device it trained on), and ``{task}`` in ``DIR``
  names the game being played, so that one spec plays every game with that game's own
  agent (``runs/agents/{task}``);
- ``{"kind": "planner", "horizon": 12, "rollouts": 1, "epsilon": 0.0}``: looks ahead in the
  game's emulator (:class:`_Planner`): game-agnostic play far above random (it needs no
  trained agent), a uniform action with probability epsilon;
- ``{"kind": "mixture", "components": [spec, ...], "weights": [w, ...]}``: each episode
  is played by one component, drawn with those weights (a planner, a weaker planner and
  random play mixed give demonstrations of several qualities).

A trained agent sees what it saw in training: each frame embedded by its encoder and the
last ``num_frames`` embeddings concatenated, repeated at an episode's first frame (as
``CatFrames`` pads).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ..config_checks import check_named_mapping, check_number
from ..devices import check_device, to_device
from ..envs import SHOOTER_ACTIONS, AtariShooterPlayer, shooter_game

__all__ = ["BehaviourPolicy", "make_policy"]

#: what a bad spec's message lists
_USAGE = ("use {kind: random}, {kind: sticky, repeat: 0.8}, {kind: epsilon_greedy, run: DIR, epsilon: 0.1, checkpoint: "
          "FRAMES, device: auto}, {kind: softmax, run: DIR, temperature: 1.0}, {kind: planner, horizon: 12, rollouts: 1, "
          "epsilon: 0.0} or {kind: mixture, components: [...], weights: [...]}; DIR may hold {task}, the game played.")
#: the longest look-ahead and the most rollouts of a planner (each action costs their
#: product in emulator steps: a horizon of 10^9 stalled the collection)
MAX_HORIZON, MAX_ROLLOUTS = 10_000, 1_000


class BehaviourPolicy:
    """Actions for ``num_envs`` envs from a seeded numpy generator; ``begin(mask)`` marks
    the envs whose episodes start now, ``act(pixels, players, playing)`` gets their current
    frames and their emulators.

    The emulators come with each call rather than at construction so that a spec is checked
    (``make_policy(spec, 1, rng)``) without any game running.

    Args:
        num_envs: the number of envs it acts for.
        rng: the numpy generator of its random draws (seeded, so that a collection replays).

    Examples:
        >>> import numpy as np
        >>> import torch
        >>> from vep_torchrl import BehaviourPolicy
        >>> from vep_torchrl.collect import make_policy
        >>> from vep_torchrl.envs import AtariShooterPlayer
        >>> class AlwaysFire(BehaviourPolicy):  # the protocol: an action per env
        ...     def act(self, pixels, players=None, playing=None):
        ...         return np.full(self.num_envs, 1)  # SHOOTER_ACTIONS[1] == "FIRE"
        >>> AlwaysFire(2, np.random.default_rng(0)).act(torch.zeros(2, 1, 84, 84, dtype=torch.uint8)).tolist()
        [1, 1]
        >>> # a planner looks ahead in the emulators it is given, and leaves them as it found them
        >>> player = AtariShooterPlayer("SpaceInvaders", seed=0)
        >>> frame = player.reset()
        >>> planner = make_policy({"kind": "planner", "horizon": 2}, 1, np.random.default_rng(0),
        ...                       "SpaceInvaders")
        >>> isinstance(planner, BehaviourPolicy)
        True
        >>> planner.begin(np.ones(1, dtype=bool))
        >>> ram = player.ram()
        >>> actions = planner.act(torch.from_numpy(frame)[None, None], [player])
        >>> actions.shape, np.array_equal(ram, player.ram())
        ((1,), True)
    """

    def __init__(self, num_envs: int, rng: np.random.Generator):
        self.num_envs, self.rng = num_envs, rng

    def begin(self, mask: np.ndarray) -> None:
        """Called with the envs starting an episode (all of them first)."""

    def act(self, pixels: torch.Tensor, players: Sequence[AtariShooterPlayer] | None = None,
            playing: np.ndarray | None = None) -> np.ndarray:
        """An action per env: ``pixels`` are the envs' frames ``[N, 1, 84, 84]``, ``players``
        their emulators (in their real state; a policy may look ahead in them but must leave
        them as it found them), ``playing`` marks the envs whose action will be used (None:
        all; a mixture's component plays only its episodes), so that a costly policy can
        skip the others."""
        raise NotImplementedError


class _Random(BehaviourPolicy):
    def act(self, pixels, players=None, playing=None) -> np.ndarray:
        return self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)


class _Sticky(BehaviourPolicy):
    def __init__(self, num_envs: int, rng: np.random.Generator, repeat: float):
        super().__init__(num_envs, rng)
        self.repeat = repeat
        self.last = self.rng.integers(0, len(SHOOTER_ACTIONS), num_envs)

    def begin(self, mask: np.ndarray) -> None:
        self.last[mask] = self.rng.integers(0, len(SHOOTER_ACTIONS), int(mask.sum()))

    def act(self, pixels, players=None, playing=None) -> np.ndarray:
        fresh = self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)
        keep = self.rng.random(self.num_envs) < self.repeat
        self.last = np.where(keep, self.last, fresh)
        return self.last.copy()


class _Mixture(BehaviourPolicy):
    def __init__(self, num_envs: int, rng: np.random.Generator, components: list[BehaviourPolicy], weights: Sequence[float]):
        super().__init__(num_envs, rng)
        ok = isinstance(weights, (list, tuple)) and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in weights)
        w = np.asarray(weights if ok else [], dtype=np.float64)
        with np.errstate(over="ignore"):
            total = w.sum()
        if not ok or len(w) != len(components) or not len(w) or (w < 0).any() or not 0 < total < math.inf:
            raise ValueError(f"a mixture needs one finite, non-negative weight per component (not all 0, with a finite "
                             f"sum), got {weights!r}.")
        self.components, self.p = components, w / w.sum()
        self.which = np.zeros(num_envs, dtype=np.int64)

    def begin(self, mask: np.ndarray) -> None:
        self.which[mask] = self.rng.choice(len(self.components), size=int(mask.sum()), p=self.p)
        for c in self.components:
            c.begin(mask)

    def act(self, pixels, players=None, playing=None) -> np.ndarray:
        playing = np.ones(self.num_envs, dtype=bool) if playing is None else playing
        actions = np.stack([c.act(pixels, players, playing & (self.which == k)) for k, c in enumerate(self.components)])
        return actions[self.which, np.arange(self.num_envs)]


class _Planner(BehaviourPolicy):
    """Look-ahead search in each game's own emulator: game-agnostic (it reads scores only),
    no trained agent needed.

    At every step, from a snapshot of the real state, each of the six actions is tried
    ``rollouts`` times for ``horizon`` agent steps, summing the raw rewards until the
    episode ends, and the action with the best mean return is taken, ties drawn uniformly
    (so a stretch with no reward in reach is played as random play). The first rollout
    repeats its action for the whole horizon; further ones follow it with uniform random
    actions. Repeating is the better and cheaper guess of what an action leads to: in 300
    step games (seeds paired), repeating scored 147 on SpaceInvaders and 112 on DemonAttack
    where random continuations scored 88 and 100 (random play 76 and 60), and three random
    continuations no more than the one repeat, at three times the cost (docs/datasets.md).

    The player is restored to the snapshot before the real step (its sticky-action
    generator included), so the dataset's frames and rewards are those of the real
    trajectory, as if nobody had looked ahead. With probability ``epsilon`` a uniform
    action is taken instead, without searching: weaker demonstrations, and faster.
    """

    def __init__(self, num_envs: int, rng: np.random.Generator, horizon: int, rollouts: int, epsilon: float):
        super().__init__(num_envs, rng)
        self.horizon, self.rollouts, self.epsilon = horizon, rollouts, epsilon

    def act(self, pixels, players=None, playing=None) -> np.ndarray:
        if players is None:
            raise ValueError("a planner looks ahead in the games' emulators: pass the envs' players to act() "
                             "(vep_torchrl.collect.play_episodes does).")
        actions = self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)  # explored, or not this policy's envs
        search = self.rng.random(self.num_envs) >= self.epsilon
        if playing is not None:
            search &= playing
        for i in np.flatnonzero(search):
            actions[i] = self._plan(players[i])
        return actions

    def _plan(self, player: AtariShooterPlayer) -> int:
        real = player.clone()
        returns = np.zeros(len(SHOOTER_ACTIONS))
        for first in range(len(SHOOTER_ACTIONS)):
            for rollout in range(self.rollouts):
                player.restore(real)
                returns[first] += self._rollout(player, first, repeat=rollout == 0)
        player.restore(real)
        best = np.flatnonzero(returns == returns.max())
        return int(best[self.rng.integers(len(best))])

    def _rollout(self, player: AtariShooterPlayer, first: int, repeat: bool) -> float:
        total, action = 0.0, first
        for _ in range(self.horizon):
            reward, ended = player.advance(action)
            total += reward
            if ended:
                break
            if not repeat:
                action = int(self.rng.integers(len(SHOOTER_ACTIONS)))
        return total


class _Agent(BehaviourPolicy):
    """A trained ``vep train`` agent, epsilon-greedy (``temperature is None``) or softmax."""

    def __init__(self, num_envs: int, rng: np.random.Generator, run: str, epsilon: float | None, temperature: float | None,
                 checkpoint: int | None = None, game: str | None = None, device: str = "auto"):
        from ..rl.train import load_trained

        super().__init__(num_envs, rng)
        check_device(device, "a trained agent's device")  # before the run is read
        if "{task}" in run:
            if game is None:
                raise ValueError(f"the agent run {run!r} names {{task}}, but no game is being played here.")
            run = run.replace("{task}", game)
        ppo, config = load_trained(run, frames=checkpoint, device=device)
        family, trained_on = config.env_family()
        if family != "atari":
            raise ValueError(f"{run} was trained on {config.env}, not on an Atari shooter: its actions mean nothing here.")
        if game is not None and shooter_game(trained_on).name != shooter_game(game).name:
            raise ValueError(f"{run} was trained on {trained_on}, not on {game}: use that game's agent "
                             "(a run path with {task} picks each game's own).")
        self.encoder, self.head, self.device = ppo.encoder.eval(), ppo.policy_head.eval(), ppo.device
        self.num_frames, self.epsilon, self.temperature = ppo.config.num_frames, epsilon, temperature
        self.stack: torch.Tensor | None = None
        self.fresh = np.ones(num_envs, dtype=bool)

    def begin(self, mask: np.ndarray) -> None:
        self.fresh |= mask

    @torch.no_grad()
    def act(self, pixels, players=None, playing=None) -> np.ndarray:  # one batched forward for every env
        emb = self.encoder(to_device(pixels, self.device)).unsqueeze(1)  # [N, 1, D]
        repeated = emb.expand(-1, self.num_frames, -1)
        shifted = repeated if self.stack is None else torch.cat([self.stack[:, 1:], emb], dim=1)
        fresh = torch.from_numpy(self.fresh).to(self.device)[:, None, None]
        self.stack = torch.where(fresh, repeated, shifted)
        self.fresh[:] = False
        logits = self.head(self.stack.flatten(1)).cpu().double()  # the draws below are numpy's (and MPS has no float64)
        if self.temperature is None:
            greedy = logits.argmax(-1).numpy()
            explore = self.rng.random(self.num_envs) < self.epsilon
            return np.where(explore, self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs), greedy)
        cdf = torch.softmax(logits / self.temperature, -1).cumsum(-1).numpy()
        u = self.rng.random((self.num_envs, 1)) * cdf[:, -1:]
        return np.minimum((cdf < u).sum(-1), len(SHOOTER_ACTIONS) - 1)


def make_policy(spec: dict[str, Any], num_envs: int, rng: np.random.Generator, game: str | None = None) -> BehaviourPolicy:
    """A behaviour policy from its spec (see the module docstring) for ``game`` (which an
    agent spec's ``{task}`` names; ``None`` only checks a spec without ``{task}``).

    Args:
        spec: the policy's spec, ``{"kind": ..., options}`` (``random``, ``sticky``,
            ``epsilon_greedy``, ``softmax``, ``planner``, ``mixture``).
        num_envs: the number of envs it acts for.
        rng: the numpy generator of its draws.
        game: the game being played (``None``: only checks a spec without ``{task}``).

    Returns:
        a :class:`BehaviourPolicy`; a bad spec raises ``ValueError`` naming the valid ones.

    Examples:
        >>> import numpy as np
        >>> from vep_torchrl.collect import make_policy
        >>> sticky = make_policy({"kind": "sticky", "repeat": 0.8}, 4, np.random.default_rng(0))
        >>> sticky.begin(np.ones(4, dtype=bool))  # every env starts an episode
        >>> sticky.act(None).tolist()  # random and sticky play need no frames
        [1, 0, 0, 5]
        >>> mixture = make_policy({"kind": "mixture", "components": [{"kind": "random"}, {"kind": "sticky"}],
        ...                        "weights": [1, 3]}, 4, np.random.default_rng(1))
        >>> mixture.begin(np.ones(4, dtype=bool))
        >>> mixture.which.tolist()  # the component playing each env's episode
        [0, 1, 1, 1]
        >>> make_policy({"kind": "greedy"}, 1, np.random.default_rng(0))
        Traceback (most recent call last):
        ...
        ValueError: bad behaviour policy {'kind': 'greedy'}: use {kind: random}, ...
    """
    check_named_mapping("a behaviour policy", spec, _USAGE)
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind == "random" and not spec:
        return _Random(num_envs, rng)
    if kind == "sticky" and set(spec) <= {"repeat"}:
        repeat = spec.get("repeat", 0.8)
        check_number("a sticky policy's repeat", repeat, low=0.0, high=1.0, high_open=True, note=" (a probability)")
        return _Sticky(num_envs, rng, float(repeat))
    agent = {"epsilon_greedy": "epsilon", "softmax": "temperature"}.get(kind) if isinstance(kind, str) else None
    if agent and "run" in spec and set(spec) <= {"run", agent, "checkpoint", "device"}:
        run, checkpoint, device = spec["run"], spec.get("checkpoint"), spec.get("device", "auto")
        if not isinstance(run, str) or not run:
            raise ValueError(f"an agent policy's run is the folder of a `vep train` run (e.g. runs/agents/{{task}}), got {run!r}.")
        check_number("an agent policy's checkpoint", checkpoint, low=0, integer=True, null=True,
                     note=" (the frames of a kept snapshot; null: the newest)")
        if not isinstance(device, str):
            raise ValueError(f"an agent policy's device is auto, cpu, cuda, cuda:N or mps, got {device!r}.")
        if agent == "epsilon":
            epsilon = spec.get("epsilon", 0.1)
            check_number("an epsilon_greedy policy's epsilon", epsilon, low=0.0, high=1.0, note=" (a probability)")
            return _Agent(num_envs, rng, run, float(epsilon), None, checkpoint, game, device)
        temperature = spec.get("temperature", 1.0)
        check_number("a softmax policy's temperature", temperature, low=0.0, low_open=True)
        return _Agent(num_envs, rng, run, None, float(temperature), checkpoint, game, device)
    if kind == "planner" and set(spec) <= {"horizon", "rollouts", "epsilon"}:
        horizon, rollouts, epsilon = spec.get("horizon", 12), spec.get("rollouts", 1), spec.get("epsilon", 0.0)
        for name, value, high in (("horizon", horizon, MAX_HORIZON), ("rollouts", rollouts, MAX_ROLLOUTS)):
            if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= high:
                raise ValueError(f"a planner's {name} is a whole number of agent steps from 1 to {high:,} (e.g. {name}: "
                                 f"{12 if name == 'horizon' else 1}; each action costs horizon x rollouts emulator "
                                 f"steps), got {value!r}.")
        if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"a planner's epsilon is a probability in [0, 1] (e.g. epsilon: 0.1), got {epsilon!r}.")
        return _Planner(num_envs, rng, horizon, rollouts, float(epsilon))
    if kind == "mixture" and set(spec) == {"components", "weights"}:
        components = spec["components"]
        if not isinstance(components, list) or not components:
            raise ValueError(f"a mixture's components are a non-empty list of policies, got {components!r}.")
        return _Mixture(num_envs, rng, [make_policy(c, num_envs, rng, game) for c in components], spec["weights"])
    raise ValueError(f"bad behaviour policy {dict(kind=kind, **spec)!r}: {_USAGE}")
