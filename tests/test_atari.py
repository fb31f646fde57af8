"""The Atari shooter suite over ale-py's vector env: action maps, specs, rewards, seeding."""

import ale_py
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs import SHOOTER_ACTIONS, SHOOTER_GAMES, AtariShooterEnv, shooter_game
from vep_torchrl.models import ConvEncoder
from vep_torchrl.transforms import encoder_transforms


@pytest.mark.parametrize("name", sorted(SHOOTER_GAMES))
def test_the_six_shared_actions_name_the_same_moves_in_every_game(name):
    game = SHOOTER_GAMES[name]
    ale = ale_py.ALEInterface()
    ale.setLoggerMode(ale_py.LoggerMode.Error)
    ale.loadROM(ale_py.roms.get_rom_path(game.rom))
    minimal = [a.name for a in ale.getMinimalActionSet()]
    expected = list(SHOOTER_ACTIONS)
    if name == "Assault":  # shoots with UP (docs/reference.md, Atari)
        expected[1] = "UP"
    assert [minimal[i] for i in game.actions] == expected


def test_game_names_and_errors():
    assert shooter_game("ALE/SpaceInvaders-v5").name == "SpaceInvaders"
    assert shooter_game("name_this_game").name == "NameThisGame"
    assert shooter_game("PhoenixNoFrameskip-v4").name == "Phoenix"
    assert {g.split for g in SHOOTER_GAMES.values()} == {"train", "test", "extra"}
    with pytest.raises(ValueError, match="'Pong' is not in the Atari shooter suite; the games are AirRaid, Carnival, DemonAttack"):
        shooter_game("Pong")
    with pytest.raises(ValueError, match=r"sticky_actions is a probability in \[0, 1\), got 1.5"):
        AtariShooterEnv("Phoenix", sticky_actions=1.5)


def test_specs_and_the_frozen_encoder_pipeline_pass_check_env_specs():
    env = AtariShooterEnv("DemonAttack", 2)
    check_env_specs(env)
    assert env.observation_spec["pixels"].shape == (2, 1, 84, 84) and env.action_spec.space.n == 6
    torch.manual_seed(0)
    piped = TransformedEnv(AtariShooterEnv("DemonAttack", 2), encoder_transforms(ConvEncoder(1, 84, 8)))
    check_env_specs(piped)
    assert piped.observation_spec["embedding_stack"].shape == (2, 32)
    with pytest.raises(ValueError, match=r"takes frames of shape \(1, 36, 36\) but the env's 'pixels' are \(1, 84, 84\)"):
        _ = TransformedEnv(AtariShooterEnv("DemonAttack", 1), encoder_transforms(ConvEncoder(1, 36, 8))).observation_spec


def test_clipped_training_rewards_raw_scores_and_episode_returns_across_resets():
    env = AtariShooterEnv("SpaceInvaders", 2, reward_clipping=True)
    env.set_seed(0)
    torch.manual_seed(0)
    td = env.rollout(1200, break_when_any_done=False)  # random play ends episodes in ~600 steps
    raw, reward = td["next", "raw_reward"], td["next", "reward"]
    assert raw.max() > 1 and torch.equal(reward, raw.sign())
    done = td["next", "done"]
    assert done.any(dim=1).all(), "every env should finish an episode"
    expected = torch.zeros(2, 1)
    for t in range(td.shape[1]):  # the running raw return restarts after each done
        expected = expected + raw[:, t]
        assert torch.equal(td["next", "episode_return"][:, t], expected)
        expected = torch.where(done[:, t], torch.zeros_like(expected), expected)
    assert torch.equal(td["next", "terminated"] | td["next", "truncated"], done)


def test_the_same_seed_replays_the_same_frames_and_another_seed_does_not():
    actions = torch.randint(0, 6, (200, 3), generator=torch.Generator().manual_seed(0))

    def frames(seed):
        env = AtariShooterEnv("Phoenix", 3)
        env.set_seed(seed)
        td, out = env.reset(), []
        for a in actions:
            td["action"] = a
            td = env.step(td)["next"]
            out.append(td["pixels"])
        env.close()
        return torch.stack(out)

    a, b, c = frames(1), frames(1), frames(2)
    assert torch.equal(a, b)
    assert not torch.equal(a, c)  # the no-op starts differ


def test_64_bit_seeds_from_torchrl_are_folded_into_ale_seeds():
    env = AtariShooterEnv("Phoenix", 2)
    env.set_seed(2**40 + 5)  # MultiSyncCollector and ParallelEnv derive seeds like these
    td = env.reset()
    env.set_seed(2**40 + 7)
    td["_reset"] = torch.tensor([[True], [False]])
    assert env.reset(td)["pixels"].shape == (2, 1, 84, 84)
    other = AtariShooterEnv("Phoenix", 2)
    other.set_seed(2**40 + 5)
    assert torch.equal(other.reset()["pixels"], td["pixels"])  # still deterministic
