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


def test_vep_train_writes_config_metrics_and_curve(tmp_path, capsys):
    import json

    from vep_torchrl.cli import main
    from vep_torchrl.models import save_encoder

    torch.manual_seed(0)
    checkpoint = save_encoder(ConvEncoder(1, 36, 16), tmp_path / "enc")
    run = tmp_path / "run"
    code = main(["train", "env=toy:2", f"encoder={checkpoint}", f"run_dir={run}", "ppo.total_frames=1024",
                 "ppo.frames_per_batch=256", "eval_episodes=2"])
    assert code == 0
    metrics = json.loads((run / "metrics.json").read_text())
    assert metrics["frames"] == 1024 and [c["frames"] for c in metrics["curve"]] == [256, 512, 768, 1024]
    assert metrics["evaluation"]["episodes"] == 2 and len(metrics["evaluation"]["returns"]) == 2
    assert all(r in (0.0, 1.0) for _, r in metrics["episode_returns"])  # the toy reward: 1 at the goal
    config = json.loads((run / "config.json").read_text())
    assert config["config"]["ppo"]["total_frames"] == 1024 and config["config"]["ppo"]["lr"] == PPOConfig().lr
    assert "torch" in config["versions"]
    assert (run / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "evaluation over 2 episodes" in capsys.readouterr().out


def test_vep_train_errors(tmp_path, capsys):
    from vep_torchrl.cli import main

    assert main(["train", "env=atari:Pong", f"run_dir={tmp_path / 'r'}"]) == 2
    assert "unknown env 'atari:Pong'; available: toy:<task>" in capsys.readouterr().err
    assert main(["train", "ppo.learning_rate=0.1"]) == 2
    assert "unknown ppo setting(s) ['learning_rate']" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
