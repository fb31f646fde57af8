"""PPO on top of a frozen encoder, from TorchRL parts (DESIGN.md section 7).

The env pipeline embeds frames with :class:`FrozenEncoder` and stacks the last four into
``"embedding_stack"``; rollouts therefore carry embeddings, not pixels, and the PPO epochs
only train the small policy and value heads. ``Collector`` gathers rollouts, ``GAE``
computes advantages, ``ClipPPOLoss`` trains the heads.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import EnvBase, RewardSum, SerialEnv, TransformedEnv
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from ..transforms import encoder_transforms

__all__ = ["PPOConfig", "train_ppo"]


@dataclass
class PPOConfig:
    """PPO hyperparameters (the authors' RLlib values, REFERENCE.md section 1, scaled to a CPU)."""

    num_envs: int = 4
    frames_per_batch: int = 512
    total_frames: int = 20_000
    epochs: int = 4
    minibatch: int = 128
    lr: float = 1e-3
    gamma: float = 0.95
    lmbda: float = 0.95
    clip_epsilon: float = 0.1
    entropy_coeff: float = 0.01
    critic_coeff: float = 0.5
    max_grad_norm: float = 0.5
    hidden: int = 0  # 0: one linear layer per head (Atari, navigation); > 0: a 2-layer MLP
    seed: int = 0


def _head(in_dim: int, out_dim: int, hidden: int) -> nn.Module:
    if hidden <= 0:
        return nn.Linear(in_dim, out_dim)
    return nn.Sequential(nn.Linear(in_dim, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, out_dim))


def train_ppo(
    make_env: Callable[[], EnvBase],
    encoder,
    config: PPOConfig,
    *,
    on_batch: Callable[[dict], None] | None = None,
) -> dict:
    """Train a PPO policy on ``make_env`` environments seen through the frozen ``encoder``.

    Returns ``{"frames", "episode_returns": [(frames, return), ...], "policy", "value"}``.
    """
    torch.manual_seed(config.seed)
    env = TransformedEnv(SerialEnv(config.num_envs, make_env), encoder_transforms(encoder))
    env.append_transform(RewardSum())
    env.set_seed(config.seed)
    n_actions = int(env.action_spec.space.n)
    in_dim = int(env.observation_spec["embedding_stack"].shape[-1])
    actor = ProbabilisticActor(
        TensorDictModule(_head(in_dim, n_actions, config.hidden), in_keys=["embedding_stack"], out_keys=["logits"]),
        in_keys=["logits"],
        spec=env.action_spec,
        distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    value = ValueOperator(_head(in_dim, 1, config.hidden), in_keys=["embedding_stack"])
    advantage = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=value, average_gae=True)
    loss = ClipPPOLoss(actor, value, clip_epsilon=config.clip_epsilon, entropy_coeff=config.entropy_coeff, critic_coeff=config.critic_coeff)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    collector = Collector(
        env, actor, frames_per_batch=config.frames_per_batch, total_frames=config.total_frames,
        auto_register_policy_transforms=False,  # a feed-forward policy: no InitTracker needed
    )
    returns: list[tuple[int, float]] = []
    frames = 0
    try:
        for data in collector:
            frames += data.numel()
            done = data["next", "done"].squeeze(-1)
            for r in data["next", "episode_reward"][done].reshape(-1).tolist():
                returns.append((frames, r))
            with torch.no_grad():
                advantage(data)
            flat = data.reshape(-1)
            for _ in range(config.epochs):
                order = torch.randperm(flat.numel())
                for start in range(0, flat.numel(), config.minibatch):
                    out = loss(flat[order[start : start + config.minibatch]])
                    total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                    optimizer.zero_grad()
                    total.backward()
                    nn.utils.clip_grad_norm_(loss.parameters(), config.max_grad_norm)
                    optimizer.step()
            collector.update_policy_weights_()
            if on_batch is not None:
                recent = [r for _, r in returns[-20:]]
                on_batch({"frames": frames, "mean_return": sum(recent) / len(recent) if recent else math.nan})
    finally:
        collector.shutdown()  # closes the env too
    return {"frames": frames, "episode_returns": returns, "policy": actor, "value": value}
