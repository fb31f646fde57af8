"""PPO on the ant maze: continuous actions, 3 steps of 9-channel pixels stacked for the encoder."""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs.ant_maze import AntMazeEnv
from vep_torchrl.models import build_encoder
from vep_torchrl.rl import PPO, PPOConfig
from vep_torchrl.rl.ppo import FrameStackEncoder, make_pipeline

MAKE = functools.partial(AntMazeEnv, "empty7x7", max_steps=40)


@pytest.fixture(scope="module")
def encoder():
    torch.manual_seed(0)
    return build_encoder({"class": "ConvEncoder", "embed_dim": 16}, (27, 64, 64))


def test_the_frozen_pipeline_embeds_27_channel_stacks(encoder):
    env = make_pipeline(MAKE, 2, encoder, trainable=False, num_frames=1, frame_stack=3)
    check_env_specs(env)
    assert env.observation_spec["embedding_stack"].shape == (2, 16) and "pixels" not in env.observation_spec.keys()
    td = env.rollout(3)
    raw = MAKE(2)
    raw.set_seed(0)
    env.set_seed(0)
    first = raw.reset()["pixels"]  # CatFrames repeats the first frame at a reset
    assert torch.allclose(env.reset()["embedding_stack"], encoder(torch.cat([first] * 3, dim=-3)), atol=1e-5)
    assert td["embedding_stack"].shape == (2, 3, 16)


def test_e2e_stacks_the_same_frames_for_a_trainable_encoder(encoder):
    env = make_pipeline(MAKE, 1, encoder, trainable=True, num_frames=1, frame_stack=3)
    check_env_specs(env)
    stack = env.reset()["pixels_stack"]
    assert stack.shape == (1, 27, 64, 64) and FrameStackEncoder(encoder, 1)(stack).shape == (1, 16)


def test_continuous_ppo_samples_bounded_actions_and_updates(encoder):
    config = PPOConfig(num_envs=2, frames_per_batch=40, total_frames=40, epochs=2, minibatch=20, hidden=32,
                       frame_stack=3, num_frames=1, gamma=0.99)
    ppo = PPO(MAKE, encoder, config, name="ant:empty7x7")
    assert ppo.continuous and ppo.policy_head.net[0].in_features == 16
    before = [p.detach().clone() for p in ppo.policy_head.parameters()]
    ppo.train(40)
    assert ppo.frames == 40 and ppo.updates == 2 * 2
    assert any(not torch.equal(a, b) for a, b in zip(before, ppo.policy_head.parameters(), strict=True))
    td = ppo.actor(ppo.env(2).reset())
    assert td["action"].shape == (2, 8) and bool((td["action"].abs() <= 1.0).all())
    result = ppo.evaluate(2, max_steps=10)
    assert result["episodes"] == 2 and result["unfinished"] == 2


def test_ant_collection_and_a_tiny_ant_experiment(tmp_path, capsys):
    import json

    from vep_torchrl.cli import main
    from vep_torchrl.data import OfflineDataset

    assert main(["collect", str(tmp_path / "d"), "--benchmark", "ant", "--mazes", "empty7x7", "--frames", "60",
                 "--policy", "{kind: random}", "--env-kwargs", "{max_steps: 30, style: [2, 3]}"]) == 0
    out = capsys.readouterr().out
    assert "empty7x7: 0/2 episodes terminated (0%), mean length 30 steps" in out
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == [] and ds.data["pixels"].shape[1:] == (9, 64, 64) and float(ds.data["next", "reward"].sum()) == 0.0
    assert main(["collect", str(tmp_path / "e"), "--benchmark", "ant", "--policy", "{kind: moonwalk}"]) == 2
    assert "bad ant-maze policy" in capsys.readouterr().err and not (tmp_path / "e").exists()

    run = tmp_path / "run"
    args = ["experiment", "benchmark=ant", "train_games=[empty7x7]", "test_games=[easy7x7a]", "methods=[tcn, random]", "seeds=[0]",
            "collect={frames_per_maze: 60, policy: {kind: random}, env_kwargs: {max_steps: 30}}",
            "pretrain={steps: 2, batch_size: 4, frame_stack: 3, checkpoint_every: 2, log_every: 2}",
            "train={env_kwargs: {max_steps: 20}, ppo: {num_envs: 2, frames_per_batch: 40, minibatch: 20, total_frames: 40, epochs: 1, collector_workers: 0}, eval_episodes: 1, eval_max_steps: 20}",
            "diagnostics={}", f"run_dir={run}"]
    assert main(args) == 0
    assert "[train] tcn on easy7x7a, seed 0" in capsys.readouterr().out
    resolved = json.loads((run / "train" / "tcn" / "easy7x7a" / "seed_0" / "config.json").read_text())["resolved"]["ppo"]
    assert (resolved["frame_stack"], resolved["hidden"], resolved["epochs"]) == (3, 256, 1)
