"""``vep train``: PPO with a frozen encoder on one env, writing a run directory.

    RUN/config.json    the full config and package versions
    RUN/metrics.json   the learning curve (frames, mean return of the last 20 episodes),
                       every episode return, and the final evaluation
    RUN/curve.png      the learning curve
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torchrl.envs import ExplorationType, TransformedEnv, set_exploration_type
from tqdm import tqdm

from ..config import YamlConfig
from ..data.schema import package_versions, write_json_atomic
from ..envs import ToyClimbEnv
from ..models import ConvEncoder, load_encoder
from ..transforms import encoder_transforms
from .ppo import PPOConfig, train_ppo

__all__ = ["TrainConfig", "run_training"]

ENVS = ("toy:<task>",)  # the Atari shooter suite joins next


@dataclass
class TrainConfig(YamlConfig):
    """A PPO run: ``env``, ``encoder`` (a checkpoint folder, or ``random`` for a frozen random
    ConvEncoder), PPO hyperparameters (``ppo.*``, see :class:`PPOConfig`) and evaluation."""

    env: str = "toy:1"
    encoder: str = "random"
    run_dir: str = "runs/train"
    seed: int = 0
    ppo: dict[str, Any] = field(default_factory=lambda: dataclasses.asdict(PPOConfig()))
    env_kwargs: dict[str, Any] = field(default_factory=lambda: {"track": 8, "max_steps": 12})
    eval_episodes: int = 10

    def validate(self) -> None:
        known = {f.name for f in dataclasses.fields(PPOConfig)}
        unknown = sorted(set(self.ppo) - known)
        if unknown:
            raise ValueError(f"unknown ppo setting(s) {unknown}; known: {sorted(known)}.")
        if not isinstance(self.eval_episodes, int) or self.eval_episodes < 0:
            raise ValueError(f"eval_episodes must be an integer >= 0, got {self.eval_episodes!r}.")


def _encoder(config: TrainConfig):
    if config.encoder == "random":  # 84x84 grayscale, as the paper's Atari and navigation frames
        torch.manual_seed(config.seed)
        return ConvEncoder(1, 84, 64)
    return load_encoder(config.encoder)


def _env_factory(config: TrainConfig, encoder):
    name, _, arg = config.env.partition(":")
    if name != "toy" or not arg.isdigit():
        raise ValueError(f"unknown env {config.env!r}; available: {', '.join(ENVS)} (e.g. toy:1).")
    size = getattr(encoder, "image_size", 84)
    return functools.partial(ToyClimbEnv, int(arg), size=size, **config.env_kwargs)


def evaluate(make_env, encoder, policy, episodes: int) -> dict[str, float]:
    """Mean return of ``episodes`` greedy episodes (the policy's most likely action)."""
    env = TransformedEnv(make_env(), encoder_transforms(encoder))
    returns = []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(episodes):
            td = env.rollout(10_000, policy)
            returns.append(float(td["next", "reward"].sum()))
    env.close()
    return {"episodes": episodes, "mean_return": sum(returns) / max(len(returns), 1), "returns": returns}


def _plot(curve: list[dict], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([c["frames"] for c in curve], [c["mean_return"] for c in curve])
    ax.set_xlabel("env frames")
    ax.set_ylabel("mean return (last 20 episodes)")
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_training(config: TrainConfig) -> dict[str, Any]:
    """Train, evaluate and write the run directory; returns what ``metrics.json`` holds."""
    run_dir = Path(config.run_dir)
    encoder = _encoder(config)
    make_env = _env_factory(config, encoder)
    ppo = PPOConfig(**{**config.ppo, "seed": config.seed})
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / "config.json", {"config": config.to_dict(), "versions": package_versions()})
    curve: list[dict] = []
    bar = tqdm(total=ppo.total_frames, desc=f"ppo {config.env}", unit="frame")

    def on_batch(metrics: dict) -> None:
        curve.append(metrics)
        bar.update(metrics["frames"] - bar.n)
        if not math.isnan(metrics["mean_return"]):
            bar.set_postfix(mean_return=f"{metrics['mean_return']:.3f}")

    out = train_ppo(make_env, encoder, ppo, on_batch=on_batch)
    bar.close()
    metrics = {
        "env": config.env,
        "encoder": config.encoder,
        "frames": out["frames"],
        "curve": curve,
        "episode_returns": out["episode_returns"],
        "evaluation": evaluate(make_env, encoder, out["policy"], config.eval_episodes),
    }
    write_json_atomic(run_dir / "metrics.json", metrics)
    _plot(curve, run_dir / "curve.png", f"PPO on {config.env}, encoder {Path(config.encoder).name}")
    return metrics
