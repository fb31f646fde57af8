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
  default the newest), and ``{task}`` in ``DIR`` names the game being played, so that one
  spec plays every game with that game's own agent (``runs/agents/{task}``);
- ``{"kind": "mixture", "components": [spec, ...], "weights": [w, ...]}``: each episode
  is played by one component, drawn with those weights.

A trained agent sees what it saw in training: each frame embedded by its encoder and the
last ``num_frames`` embeddings concatenated, repeated at an episode's first frame (as
``CatFrames`` pads).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ..envs import SHOOTER_ACTIONS, shooter_game

__all__ = ["BehaviourPolicy", "make_policy"]


class BehaviourPolicy:
    """Actions for ``num_envs`` envs from a seeded numpy generator; ``begin(mask)`` marks
    the envs whose episodes start now, ``act(pixels)`` gets their current frames."""

    def __init__(self, num_envs: int, rng: np.random.Generator):
        self.num_envs, self.rng = num_envs, rng

    def begin(self, mask: np.ndarray) -> None:
        """Called with the envs starting an episode (all of them first)."""

    def act(self, pixels: torch.Tensor) -> np.ndarray:
        raise NotImplementedError


class _Random(BehaviourPolicy):
    def act(self, pixels: torch.Tensor) -> np.ndarray:
        return self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)


class _Sticky(BehaviourPolicy):
    def __init__(self, num_envs: int, rng: np.random.Generator, repeat: float):
        super().__init__(num_envs, rng)
        if not 0.0 <= repeat < 1.0:
            raise ValueError(f"a sticky policy's repeat is a probability in [0, 1), got {repeat}.")
        self.repeat = repeat
        self.last = self.rng.integers(0, len(SHOOTER_ACTIONS), num_envs)

    def begin(self, mask: np.ndarray) -> None:
        self.last[mask] = self.rng.integers(0, len(SHOOTER_ACTIONS), int(mask.sum()))

    def act(self, pixels: torch.Tensor) -> np.ndarray:
        fresh = self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs)
        keep = self.rng.random(self.num_envs) < self.repeat
        self.last = np.where(keep, self.last, fresh)
        return self.last.copy()


class _Mixture(BehaviourPolicy):
    def __init__(self, num_envs: int, rng: np.random.Generator, components: list[BehaviourPolicy], weights: Sequence[float]):
        super().__init__(num_envs, rng)
        w = np.asarray(weights, dtype=np.float64)
        if len(w) != len(components) or not len(w) or (w < 0).any() or w.sum() <= 0:
            raise ValueError(f"a mixture needs one non-negative weight per component (not all 0), got {list(weights)}.")
        self.components, self.p = components, w / w.sum()
        self.which = np.zeros(num_envs, dtype=np.int64)

    def begin(self, mask: np.ndarray) -> None:
        self.which[mask] = self.rng.choice(len(self.components), size=int(mask.sum()), p=self.p)
        for c in self.components:
            c.begin(mask)

    def act(self, pixels: torch.Tensor) -> np.ndarray:
        actions = np.stack([c.act(pixels) for c in self.components])
        return actions[self.which, np.arange(self.num_envs)]


class _Agent(BehaviourPolicy):
    """A trained ``vep train`` agent, epsilon-greedy (``temperature is None``) or softmax."""

    def __init__(self, num_envs: int, rng: np.random.Generator, run: str, epsilon: float | None, temperature: float | None,
                 checkpoint: int | None = None, game: str | None = None):
        from ..rl.train import load_trained

        super().__init__(num_envs, rng)
        if epsilon is not None and not 0.0 <= epsilon <= 1.0:
            raise ValueError(f"epsilon is a probability in [0, 1], got {epsilon}.")
        if temperature is not None and temperature <= 0:
            raise ValueError(f"a softmax temperature must be > 0, got {temperature}.")
        if "{task}" in run:
            if game is None:
                raise ValueError(f"the agent run {run!r} names {{task}}, but no game is being played here.")
            run = run.replace("{task}", game)
        ppo, config = load_trained(run, frames=checkpoint)
        family, trained_on = config.env_family()
        if family != "atari":
            raise ValueError(f"{run} was trained on {config.env}, not on an Atari shooter: its actions mean nothing here.")
        if game is not None and shooter_game(trained_on).name != shooter_game(game).name:
            raise ValueError(f"{run} was trained on {trained_on}, not on {game}: use that game's agent "
                             "(a run path with {task} picks each game's own).")
        self.encoder, self.head = ppo.encoder.eval(), ppo.policy_head.eval()
        self.num_frames, self.epsilon, self.temperature = ppo.config.num_frames, epsilon, temperature
        self.stack: torch.Tensor | None = None
        self.fresh = np.ones(num_envs, dtype=bool)

    def begin(self, mask: np.ndarray) -> None:
        self.fresh |= mask

    @torch.no_grad()
    def act(self, pixels: torch.Tensor) -> np.ndarray:
        emb = self.encoder(pixels).unsqueeze(1)  # [N, 1, D]
        repeated = emb.expand(-1, self.num_frames, -1)
        shifted = repeated if self.stack is None else torch.cat([self.stack[:, 1:], emb], dim=1)
        self.stack = torch.where(torch.from_numpy(self.fresh)[:, None, None], repeated, shifted)
        self.fresh[:] = False
        logits = self.head(self.stack.flatten(1)).double()
        if self.temperature is None:
            greedy = logits.argmax(-1).numpy()
            explore = self.rng.random(self.num_envs) < self.epsilon
            return np.where(explore, self.rng.integers(0, len(SHOOTER_ACTIONS), self.num_envs), greedy)
        cdf = torch.softmax(logits / self.temperature, -1).cumsum(-1).numpy()
        u = self.rng.random((self.num_envs, 1)) * cdf[:, -1:]
        return np.minimum((cdf < u).sum(-1), len(SHOOTER_ACTIONS) - 1)


def make_policy(spec: dict[str, Any], num_envs: int, rng: np.random.Generator, game: str | None = None) -> BehaviourPolicy:
    """A behaviour policy from its spec (see the module docstring) for ``game`` (which an
    agent spec's ``{task}`` names; ``None`` only checks a spec without ``{task}``)."""
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind == "random" and not spec:
        return _Random(num_envs, rng)
    if kind == "sticky" and set(spec) <= {"repeat"}:
        return _Sticky(num_envs, rng, float(spec.get("repeat", 0.8)))
    if kind == "epsilon_greedy" and "run" in spec and set(spec) <= {"run", "epsilon", "checkpoint"}:
        return _Agent(num_envs, rng, str(spec["run"]), float(spec.get("epsilon", 0.1)), None, spec.get("checkpoint"), game)
    if kind == "softmax" and "run" in spec and set(spec) <= {"run", "temperature", "checkpoint"}:
        return _Agent(num_envs, rng, str(spec["run"]), None, float(spec.get("temperature", 1.0)), spec.get("checkpoint"), game)
    if kind == "mixture" and set(spec) == {"components", "weights"}:
        return _Mixture(num_envs, rng, [make_policy(c, num_envs, rng, game) for c in spec["components"]], spec["weights"])
    raise ValueError(
        f"bad behaviour policy {dict(kind=kind, **spec)!r}: use {{kind: random}}, {{kind: sticky, repeat: 0.8}}, "
        "{kind: epsilon_greedy, run: DIR, epsilon: 0.1, checkpoint: FRAMES}, {kind: softmax, run: DIR, temperature: 1.0} "
        "or {kind: mixture, components: [...], weights: [...]}; DIR may hold {task}, the game played."
    )
