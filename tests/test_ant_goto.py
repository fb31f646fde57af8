"""The ant's state-based go-to-target task, its PPO policy and the waypoint follower."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from vep_torchrl.collect.ant import GoToPolicy
from vep_torchrl.envs.ant_goto import (
    GOTO_OBS_SIZE,
    TARGET_HORIZON,
    AntGoToEnv,
    FollowerDemonstrator,
    goto_observation,
)
from vep_torchrl.envs.ant_maze import AntMaze, Placement, wall_clearance


def _rotate(v, angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def test_the_observation_does_not_depend_on_where_the_ant_is_or_faces():
    a, b = AntMaze("empty7x7", render=False, physics_dt=0.005), AntMaze("empty7x7", render=False, physics_dt=0.005)
    (sa, ya), (sb, yb) = ((-2.0, 1.0), 0.3), ((3.0, -2.5), 2.4)
    a.reset(placement=Placement(sa, ya, (0.0, 0.0)))
    b.reset(placement=Placement(sb, yb, (0.0, 0.0)))
    offset = np.array([1.2, -0.7])  # the target, relative to the start, in a's world frame
    rng = np.random.default_rng(0)
    for step in range(12):
        target_a = a.position() + offset
        target_b = b.position() + _rotate(offset, yb - ya)
        oa, ob = goto_observation(a, target_a), goto_observation(b, target_b)
        assert oa.shape == (GOTO_OBS_SIZE,) and oa.dtype == np.float32
        np.testing.assert_allclose(oa, ob, atol=2e-4 if step else 1e-6)
        action = rng.uniform(-1, 1, 8)
        a.step(action)
        b.step(action)
    at_rest = AntMaze("empty7x7", render=False)
    at_rest.reset(placement=Placement((0.0, 0.0), np.pi / 2, (0.0, 0.0)))
    o = goto_observation(at_rest, (0.0, 10.0))  # straight ahead (the ant faces +y), far
    np.testing.assert_allclose(o[1:4], [0.0, 0.0, 1.0], atol=1e-6)  # upright
    np.testing.assert_allclose(o[-2:], [TARGET_HORIZON, 0.0], atol=1e-5)  # clipped, in the heading frame
    np.testing.assert_allclose(goto_observation(at_rest, (-1.0, 0.0))[-2:], [0.0, 1.0], atol=1e-5)  # to its left


def test_the_reward_is_the_distance_decrease_plus_a_bonus_per_target():
    env = AntGoToEnv(num_envs=3, target_distance=(1.0, 2.5), reach_radius=0.8, max_steps=60, seed=1)
    check_env_specs(env)
    env.set_seed(4)
    torch.manual_seed(0)
    td = env.rollout(60, break_when_any_done=False)  # uniform random actions
    dist = td["observation"][..., -2:].norm(dim=-1)  # targets stay within the horizon: the true distance
    next_dist = td["next", "observation"][..., -2:].norm(dim=-1)
    reached = (td["next", "targets_reached"] - td["targets_reached"]).squeeze(-1)
    reward = td["next", "reward"].squeeze(-1)
    steady = reached == 0
    assert steady.any()
    torch.testing.assert_close(reward[steady], (dist - next_dist)[steady], atol=1e-5, rtol=0)
    assert torch.equal(td["next", "truncated"][:, -1].squeeze(-1), torch.ones(3, dtype=torch.bool))
    torch.testing.assert_close(td["next", "episode_return"][:, -1, 0], reward.sum(1), atol=1e-4, rtol=0)
    assert float(dist.max()) <= 2.5 + 0.3 and float(dist[:, 0].min()) >= 1.0 - 1e-4  # drawn 1-2.5 m away (the ant moves)


def test_targets_keep_their_distance_and_clearance_over_many_draws():
    env = AntGoToEnv("medium7x7a", num_envs=1, target_distance=(1.0, 3.0), clearance=0.6, seed=0)
    env.set_seed(0)
    env.reset()
    pos = env.ants[0].position()
    points = np.stack([env.draw_target(0) for _ in range(300)])
    assert (wall_clearance(points, env.ants[0].walls) >= 0.6 - 1e-9).all()
    near = np.hypot(*(points - pos).T)
    fallback = np.isin(points, env._fallback).all(1)
    assert ((near >= 1.0 - 1e-9) & (near <= 3.0 + 1e-9) | fallback).all()
    assert len(np.unique(points.round(6), axis=0)) > 250  # random, not one repeated point


def test_an_ant_on_its_back_ends_the_episode_and_bad_settings_are_refused():
    env = AntGoToEnv(num_envs=2, seed=0)
    td = env.reset()
    ant = env.ants[1]
    ant.data.qpos[2] = 0.5
    ant.data.qpos[3:7] = [0.0, 1.0, 0.0, 0.0]  # half a turn about x: upside down
    import mujoco

    mujoco.mj_forward(ant.model, ant.data)
    out = env.step(td.set("action", torch.zeros(2, 8)))
    assert out["next", "terminated"].squeeze(-1).tolist() == [False, True]
    with pytest.raises(ValueError, match="0 < low <= high"):
        AntGoToEnv(target_distance=(3.0, 1.0))
    with pytest.raises(ValueError, match="reach_radius must be > 0"):
        AntGoToEnv(reach_radius=0.0)


def test_train_a_go_to_policy_and_follow_waypoints_with_its_checkpoints(tmp_path, capsys):
    from vep_torchrl.cli import main
    from vep_torchrl.data import OfflineDataset
    from vep_torchrl.rl.train import TrainConfig, load_trained

    run = tmp_path / "goto"
    args = ["train", "env=antgoto:empty7x7", "encoder=none", f"run_dir={run}", "checkpoint_every=256", "keep_checkpoints=5",
            "ppo={num_envs: 4, frames_per_batch: 256, minibatch: 128, total_frames: 512, epochs: 1, collector_workers: 0}",
            "eval_episodes=2", "eval_max_steps=20", "env_kwargs={max_steps: 50}"]
    assert main(args) == 0
    early, _ = load_trained(run, frames=256)
    final = GoToPolicy(run)
    assert early.frames == 256 and final.frames == 512 and early.encoder is None
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at 300 frames; it keeps \[256, 512\]"):
        load_trained(run, frames=300)
    action = final(np.zeros(GOTO_OBS_SIZE, dtype=np.float32))
    assert action.shape == (8,) and np.all(np.abs(action) <= 1.0)

    env = AntMaze("medium7x7a", render=False, start_goal="random", max_steps=30)
    env.reset(np.random.default_rng(0))
    demo = FollowerDemonstrator(env, GoToPolicy(run, checkpoint=256), np.random.default_rng(1), noise=0.1)
    demo.begin()
    for _ in range(30):
        _, terminated, truncated = env.step(demo.act())
    assert truncated or terminated

    assert main(["collect", str(tmp_path / "d"), "--benchmark", "ant", "--mazes", "empty7x7", "--frames", "40",
                 "--policy", f"{{kind: follower, run: {run}, checkpoint: 256, detour: 0.1}}", "--env-kwargs", "{max_steps: 20}"]) == 0
    assert "empty7x7: 0/2 episodes terminated" in capsys.readouterr().out
    assert OfflineDataset.load(tmp_path / "d").validate() == []
    assert main(["collect", str(tmp_path / "e"), "--benchmark", "ant", "--policy", f"{{kind: follower, run: {run}, checkpoint: 7}}"]) == 2
    assert "no checkpoint at 7 frames" in capsys.readouterr().err and not (tmp_path / "e").exists()

    from vep_torchrl.rl import PPO, PPOConfig

    with pytest.raises(ValueError, match=r"without an encoder the heads read only ppo\.extra_keys"):
        PPO(AntGoToEnv, None, PPOConfig())
    with pytest.raises(ValueError, match="train it with encoder=none"):
        TrainConfig(env="antgoto:empty7x7", encoder="random").validate()
    with pytest.raises(ValueError, match=r"encoder=none trains heads on ppo\.extra_keys alone"):
        TrainConfig(env="ant:empty7x7", encoder="none").validate()
