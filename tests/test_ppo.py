"""PPO on a frozen encoder learns the toy climbing task, where a random policy almost never succeeds."""

import functools

import torch

from vep_torchrl.envs import ToyClimbEnv
from vep_torchrl.models import ConvEncoder
from vep_torchrl.rl import PPOConfig, train_ppo


def test_ppo_with_a_frozen_encoder_learns_to_climb():
    # track 8 in 12 steps: a random policy needs >= 10 ups out of 12 (p ~ 2%); "always up" wins
    make_env = functools.partial(ToyClimbEnv, 0, size=36, track=8, max_steps=12)
    torch.manual_seed(0)
    encoder = ConvEncoder(1, 36, 16)  # frozen at its random initialisation
    before = [p.clone() for p in encoder.parameters()]
    out = train_ppo(make_env, encoder, PPOConfig(total_frames=12_288, frames_per_batch=512, seed=0))
    returns = [r for _, r in out["episode_returns"]]
    first, last = returns[:40], returns[-40:]
    assert sum(first) / len(first) < 0.2
    assert sum(last) / len(last) >= 0.9
    assert all(torch.equal(a, b) for a, b in zip(before, encoder.parameters(), strict=True))  # stayed frozen
    assert out["frames"] == 12_288
