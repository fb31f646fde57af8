"""Monte Carlo values (paper Eq. 3): exact against an independent loop and TorchRL's reward2go."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import GymEnv, TransformedEnv
from torchrl.objectives.value.functional import reward2go

from vep_torchrl import MonteCarloValue, monte_carlo_values, normalize_per_task


def loop_values(reward, done, gamma, reset_on_reward=False, binarize=True):
    """Straightforward backward recursion, float64, one frame at a time."""
    out = torch.zeros(len(reward), dtype=torch.float64)
    g = 0.0
    for t in range(len(reward) - 1, -1, -1):
        if done[t]:
            g = 0.0
        r = (1.0 if reward[t] > 0 else 0.0) if binarize else float(reward[t])
        if reset_on_reward and r != 0:
            g = 0.0
        g = r + gamma * g
        out[t] = g
    return out


def random_layout(gen, n, reward_p=0.1, done_p=0.03, raw=False):
    reward = (torch.rand(n, generator=gen) < reward_p).float()
    if raw:
        reward = reward * torch.randn(n, generator=gen) * 3
    done = torch.rand(n, generator=gen) < done_p
    done[-1] = True
    return reward, done


@pytest.mark.parametrize("reset_on_reward", [False, True])
def test_matches_independent_loop_on_thousands_of_layouts(reset_on_reward):
    gen = torch.Generator().manual_seed(1)
    for _ in range(2000):
        n = int(torch.randint(1, 200, (1,), generator=gen))
        gamma = float(torch.empty(1).uniform_(0.5, 1.0, generator=gen))
        reward, done = random_layout(gen, n, reward_p=float(torch.rand(1, generator=gen)) * 0.5)
        got = monte_carlo_values(reward, done, gamma=gamma, reset_on_reward=reset_on_reward)
        want = loop_values(reward.tolist(), done.tolist(), gamma, reset_on_reward)
        torch.testing.assert_close(got.double(), want, rtol=2e-6, atol=1e-30)


def test_raw_rewards_match_loop():
    gen = torch.Generator().manual_seed(2)
    for _ in range(500):
        n = int(torch.randint(1, 150, (1,), generator=gen))
        reward, done = random_layout(gen, n, raw=True)
        for reset in (False, True):
            got = monte_carlo_values(reward, done, gamma=0.9, reset_on_reward=reset, binarize=False)
            want = loop_values(reward.tolist(), done.tolist(), 0.9, reset, binarize=False)
            torch.testing.assert_close(got.double(), want, rtol=1e-5, atol=1e-6)


def test_matches_torchrl_reward2go_on_thousands_of_layouts():
    gen = torch.Generator().manual_seed(3)
    for _ in range(1000):
        n = int(torch.randint(2, 300, (1,), generator=gen))
        reward, done = random_layout(gen, n)
        got = monte_carlo_values(reward.unsqueeze(-1), done.unsqueeze(-1), gamma=0.95)
        want = reward2go(reward.unsqueeze(-1), done.unsqueeze(-1), 0.95)
        assert got.shape == (n, 1)
        # reward2go drops discount factors below 1e-7, a truncation of at most ~1e-6 here
        torch.testing.assert_close(got, want, rtol=1e-5, atol=2e-6)


def test_reset_mode_matches_reward2go_on_segments_cut_at_rewards():
    """With reset_on_reward, each reward ends a segment: reward2go with done at rewards."""
    gen = torch.Generator().manual_seed(4)
    for _ in range(1000):
        n = int(torch.randint(2, 300, (1,), generator=gen))
        reward, done = random_layout(gen, n)
        got = monte_carlo_values(reward, done, gamma=0.95, reset_on_reward=True)
        cut = done | (reward > 0)
        want = reward2go(reward.unsqueeze(-1), cut.unsqueeze(-1), 0.95).squeeze(-1)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=2e-6)


def test_reset_mode_is_gamma_to_steps_to_next_reward():
    reward = torch.tensor([0, 0, 1, 0, 1, 0, 0, 0.0])
    done = torch.tensor([0, 0, 0, 0, 0, 0, 0, 1]).bool()
    v = monte_carlo_values(reward, done, gamma=0.5, reset_on_reward=True)
    torch.testing.assert_close(v, torch.tensor([0.25, 0.5, 1, 0.5, 1, 0, 0, 0]))
    v = monte_carlo_values(reward, done, gamma=0.5)
    torch.testing.assert_close(v, torch.tensor([0.25 + 0.0625, 0.5 + 0.125, 1.25, 0.5, 1, 0, 0, 0]))


def test_values_stop_at_episode_ends_and_are_zero_after_last_reward():
    reward = torch.tensor([0, 1, 0, 0, 0, 1.0])
    done = torch.tensor([0, 0, 1, 0, 0, 1]).bool()
    v = monte_carlo_values(reward, done, gamma=0.9)
    torch.testing.assert_close(v, torch.tensor([0.9, 1, 0, 0.81, 0.9, 1]))


def test_binarize_counts_positive_rewards_as_one_and_drops_negatives():
    reward = torch.tensor([5.0, -3.0, 0.5])
    done = torch.tensor([False, False, True])
    v = monte_carlo_values(reward, done, gamma=0.5)
    torch.testing.assert_close(v, torch.tensor([1.0 + 0.25, 0.5, 1.0]))


def test_long_gaps_are_exact_not_truncated():
    # 400 steps before a reward: reward2go's 1e-7 cut-off gives 0, the exact value is 0.95^400
    reward = torch.zeros(401)
    reward[-1] = 1
    done = torch.zeros(401, dtype=torch.bool)
    done[-1] = True
    v = monte_carlo_values(reward, done, gamma=0.95)
    assert v[0].item() == pytest.approx(0.95**400, rel=1e-6)
    assert v[0] > 0


def test_dense_rewards_over_a_long_episode():
    n = 50_000
    reward = torch.ones(n)
    done = torch.zeros(n, dtype=torch.bool)
    done[-1] = True
    v = monte_carlo_values(reward, done, gamma=0.99)
    k = torch.arange(n, 0, -1, dtype=torch.float64)
    torch.testing.assert_close(v.double(), (1 - 0.99**k) / (1 - 0.99), rtol=1e-5, atol=0)


@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
def test_non_finite_rewards_are_rejected_with_their_frame(bad):
    reward = torch.zeros(5)
    reward[3] = bad
    with pytest.raises(ValueError, match=r"non-finite.*frame 3"):
        monte_carlo_values(reward, torch.ones(5, dtype=torch.bool), gamma=0.9)


def test_open_final_episode_is_an_error_unless_allowed():
    reward = torch.tensor([0, 1, 0, 0, 1.0])
    done = torch.tensor([0, 1, 0, 0, 0]).bool()
    with pytest.raises(ValueError, match=r"last episode \(frames 2\.\.4\) has no done.*truncated"):
        monte_carlo_values(reward, done, gamma=0.9)
    v = monte_carlo_values(reward, done, gamma=0.9, allow_open_end=True)
    torch.testing.assert_close(v, torch.tensor([0.9, 1, 0.81, 0.9, 1]))
    assert not done[-1]  # the input is not modified


def test_mismatched_lengths_and_bad_shapes_and_gamma():
    with pytest.raises(ValueError, match="same length, got 4 rewards and 3 done"):
        monte_carlo_values(torch.zeros(4), torch.ones(3, dtype=torch.bool), gamma=0.9)
    with pytest.raises(ValueError, match=r"shape \[N\] or \[N, 1\]"):
        monte_carlo_values(torch.zeros(2, 3), torch.ones(2, 3, dtype=torch.bool), gamma=0.9)
    with pytest.raises(ValueError, match=r"gamma must lie in \(0, 1\]"):
        monte_carlo_values(torch.zeros(2), torch.ones(2, dtype=torch.bool), gamma=1.5)


def test_normalize_per_task_maps_into_unit_interval():
    values = torch.tensor([0.5, 2.0, 0.0, 3.0, 1.5])
    task = torch.tensor([0, 0, 0, 1, 1])
    torch.testing.assert_close(normalize_per_task(values, task), torch.tensor([0.25, 1.0, 0.0, 1.0, 0.5]))
    with pytest.raises(ValueError, match="negative"):
        normalize_per_task(torch.tensor([-1.0, 1.0]))


def flat_dataset(gen, n_episodes=30, tasks=2):
    rewards, dones, episodes, steps, task_ids = [], [], [], [], []
    for e in range(n_episodes):
        length = int(torch.randint(5, 40, (1,), generator=gen))
        r = (torch.rand(length, generator=gen) < 0.15).float()
        r[-1] = 1.0 if e % 3 else r[-1]
        d = torch.zeros(length, dtype=torch.bool)
        d[-1] = True
        rewards.append(r)
        dones.append(d)
        episodes.append(torch.full((length,), e))
        steps.append(torch.arange(length))
        task_ids.append(torch.full((length,), e % tasks))
    r, d = torch.cat(rewards), torch.cat(dones)
    n = r.numel()
    return TensorDict(
        {
            ("next", "reward"): r.unsqueeze(-1),
            ("next", "done"): d.unsqueeze(-1),
            "episode": torch.cat(episodes),
            "step": torch.cat(steps),
            "task": torch.cat(task_ids),
        },
        [n],
    )


def test_transform_on_a_flat_dataset_with_per_task_normalisation():
    td = flat_dataset(torch.Generator().manual_seed(5))
    t = MonteCarloValue(0.95, normalize=True)
    out = t(td.clone())
    raw = loop_values(td["next", "reward"].squeeze(-1).tolist(), td["next", "done"].squeeze(-1).tolist(), 0.95)
    for task in (0, 1):
        m = td["task"] == task
        torch.testing.assert_close(out["mc_value"][m].double(), raw[m] / raw[m].max(), rtol=1e-5, atol=1e-7)
    assert out["mc_value"].max() == 1.0 and out["mc_value"].min() == 0.0


def test_transform_rejects_unordered_episodes_and_tasks_without_reward():
    td = flat_dataset(torch.Generator().manual_seed(6))
    shuffled = td[torch.randperm(td.numel(), generator=torch.Generator().manual_seed(0))]
    with pytest.raises(ValueError, match="not contiguous and time-ordered"):
        MonteCarloValue(0.95)(shuffled)
    bad_steps = td.clone()
    bad_steps["step"][3] = 7
    with pytest.raises(ValueError, match="not time-ordered at 2->3"):
        MonteCarloValue(0.95)(bad_steps)
    no_reward = td.clone()
    no_reward["next", "reward"][no_reward["task"] == 1] = 0
    with pytest.raises(ValueError, match=r"'right' \(task 1\) has \d+ frames but none with a non-zero value"):
        MonteCarloValue(0.95, task_names=["left", "right"])(no_reward)


def test_transform_on_windows_treats_row_ends_as_truncation():
    gen = torch.Generator().manual_seed(7)
    reward = (torch.rand(4, 10, 1, generator=gen) < 0.3).float()
    done = torch.rand(4, 10, 1, generator=gen) < 0.1
    td = TensorDict({("next", "reward"): reward, ("next", "done"): done}, [4, 10])
    out = MonteCarloValue(0.9, reset_on_reward=True)(td)
    assert out["mc_value"].shape == (4, 10)
    for b in range(4):
        d = done[b].squeeze(-1).clone()
        d[-1] = True
        want = loop_values(reward[b].squeeze(-1).tolist(), d.tolist(), 0.9, True)
        torch.testing.assert_close(out["mc_value"][b].double(), want, rtol=1e-6, atol=0)


def test_transform_as_replay_buffer_transform_on_slices():
    td = flat_dataset(torch.Generator().manual_seed(8))
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(td.numel()),
        sampler=SliceSampler(slice_len=8, traj_key="episode", strict_length=False, output_layout="batch_time"),
        batch_size=32,
        transform=MonteCarloValue(0.95),
    )
    rb.extend(td)
    sample = rb.sample()
    assert sample.batch_size == (4, 8)
    for row in sample:
        valid = row["collector", "mask"]  # short episodes are padded at the end
        r = row["next", "reward"].squeeze(-1)[valid]
        d = row["next", "done"].squeeze(-1)[valid].clone()
        d[-1] = True
        want = loop_values(r.tolist(), d.tolist(), 0.95)
        torch.testing.assert_close(row["mc_value"][valid].double(), want, rtol=1e-6, atol=0)


def test_transform_refuses_env_pipelines():
    pytest.importorskip("gymnasium")
    env = GymEnv("CartPole-v1")
    with pytest.raises(RuntimeError, match=r"cannot run in an\s+environment's step"):
        TransformedEnv(env, MonteCarloValue(0.95))


def test_transform_checks_keys():
    with pytest.raises(ValueError, match="in_keys=\\(reward_key, done_key\\)"):
        MonteCarloValue(0.95, in_keys=[("next", "reward")])
    with pytest.raises(ValueError, match="gamma"):
        MonteCarloValue(0.0)
