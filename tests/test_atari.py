"""The Atari shooter suite over ale-py's vector env: action maps, specs, rewards, seeding; and the
single-game player of collection, whose frames are the vector env's, with RAM and snapshots."""

import ale_py
import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs import SHOOTER_ACTIONS, SHOOTER_GAMES, AtariShooterEnv, AtariShooterPlayer, shooter_game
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


# -- AtariShooterPlayer: one game on ale_py.ALEInterface, with RAM and snapshots ----------------


def _random_actions(steps: int, seed: int = 0) -> list[int]:
    return np.random.default_rng(seed).integers(0, 6, steps).tolist()


@pytest.mark.parametrize(("name", "steps", "max_frames"), [
    ("SpaceInvaders", 800, 108_000),  # a game over (random play loses in ~600 steps)
    ("Phoenix", 450, 402),  # truncated in the middle of a step: 402 is not a multiple of the frame skip
    ("Assault", 300, 1000),  # shoots with UP (the action map); truncated at the end of a step
])
def test_the_player_makes_the_vector_envs_frames_bit_for_bit(name, steps, max_frames):
    env = AtariShooterEnv(name, 1, noop_max=0, max_episode_frames=max_frames)
    env.set_seed(7)
    player = AtariShooterPlayer(name, 7, noop_max=0, max_episode_frames=max_frames)
    td = env.reset()
    assert np.array_equal(player.reset(), td["pixels"][0, 0].numpy())
    ends = 0
    for action in _random_actions(steps):
        td["action"] = torch.tensor([action])
        td, following = env.step_and_maybe_reset(td)
        frame, reward, terminated, truncated = player.step(action)
        assert np.array_equal(frame, td["next", "pixels"][0, 0].numpy())
        assert (reward, terminated, truncated) == (td["next", "raw_reward"].item(), td["next", "terminated"].item(),
                                                   td["next", "truncated"].item())
        if terminated or truncated:  # the end frame pools what the buffers hold; then a reset, with the next seed
            ends += 1
            assert np.array_equal(player.reset(), following["pixels"][0, 0].numpy())
        td = following
    assert ends >= 1


def test_area_resize_averages_each_output_pixels_area_and_rounds_like_opencv():
    from vep_torchrl.envs.atari_ale import AreaResize

    def overlaps(src, dst):  # weights from first principles: the overlap of output cell d with source pixel k
        edges = np.arange(dst + 1) * src / dst
        k = np.arange(src)
        return np.clip(np.minimum(edges[1:, None], k + 1) - np.maximum(edges[:-1, None], k), 0, None) * dst / src

    resize = AreaResize((210, 160), (84, 84))
    image = np.random.default_rng(0).integers(0, 256, (210, 160), dtype=np.uint8)
    exact = overlaps(210, 84) @ image.astype(np.float64) @ overlaps(160, 84).T
    diff = np.abs(resize(image).astype(np.float64) - exact)
    assert diff.max() <= 0.5 + 1e-4  # rounded to nearest: off by at most a float32 rounding at a .5
    assert np.array_equal(resize(np.full((210, 160), 77, dtype=np.uint8)), np.full((84, 84), 77, dtype=np.uint8))
    with pytest.raises(ValueError, match=r"expects a uint8 image of shape \(210, 160\)"):
        resize(np.zeros((84, 84), dtype=np.uint8))
    with pytest.raises(ValueError, match="only shrinks"):
        AreaResize((84, 84), (210, 160))


def test_snapshots_restore_the_game_its_random_generator_and_ram_exactly():
    # sticky actions draw from the emulator's generator: a restore must bring it back too
    looked_ahead = AtariShooterPlayer("DemonAttack", 3, sticky_actions=0.25)
    untouched = AtariShooterPlayer("DemonAttack", 3, sticky_actions=0.25)
    assert np.array_equal(looked_ahead.reset(), untouched.reset())
    actions = _random_actions(120, seed=1)
    rams = []
    for t, action in enumerate(actions):
        if t % 10 == 0:  # wander off for a while, then come back
            snapshot = looked_ahead.clone()
            for other in _random_actions(15, seed=t):
                looked_ahead.advance(other)
            looked_ahead.step(5)
            looked_ahead.restore(snapshot)
        assert np.array_equal(looked_ahead.ram(), untouched.ram())
        a, b = looked_ahead.step(action), untouched.step(action)
        assert np.array_equal(a[0], b[0]) and a[1:] == b[1:]
        rams.append(untouched.ram())
    assert rams[0].dtype == np.uint8 and rams[0].shape == (128,)
    assert len({r.tobytes() for r in rams}) > 100  # the RAM follows the game


def test_a_players_seed_fixes_its_no_op_starts():
    first = [AtariShooterPlayer("Phoenix", seed).reset() for seed in (1, 1, 2, 3, 4)]
    assert np.array_equal(first[0], first[1])
    assert any(not np.array_equal(first[0], f) for f in first[2:])  # 0-29 no-op frames: some start elsewhere
    with pytest.raises(ValueError, match=r"sticky_actions is a probability in \[0, 1\), got 1.0"):
        AtariShooterPlayer("Phoenix", 0, sticky_actions=1.0)


def test_episodic_life_ends_training_episodes_at_each_lost_life_and_plays_the_game_on():
    """DeepMind's EpisodicLifeEnv: the same game, frame for frame, as without it; a lost life
    is a terminated step whose reset continues from its last frame, and the score of the
    whole game is reported at game over."""
    steps, n = 3000, 2
    rng = np.random.default_rng(0)
    actions = torch.from_numpy(rng.integers(0, len(SHOOTER_ACTIONS), size=(steps, n)))
    runs = {}
    for episodic in (False, True):
        env = AtariShooterEnv("DemonAttack", n, episodic_life=episodic, reward_clipping=True)
        env.set_seed(7)
        td, log = env.reset(), []
        for t in range(steps):
            before = td["pixels"].clone()
            td, nxt = env.step_and_maybe_reset(td.set("action", actions[t]))
            step = td["next"]
            log.append({k: step[k].squeeze(-1).clone() for k in ("pixels", "raw_reward", "episode_return", "lives",
                                                                    "terminated", "done", "game_over")}
                       | {"after_reset": nxt["pixels"].clone(), "before": before, "reset_return": nxt["episode_return"].clone()})
            td = nxt
        env.close()
        runs[episodic] = log
    lost_lives, games = 0, 0
    for plain, ep in zip(runs[False], runs[True], strict=True):
        assert torch.equal(plain["pixels"], ep["pixels"]) and torch.equal(plain["raw_reward"], ep["raw_reward"])
        assert torch.equal(plain["episode_return"], ep["episode_return"])  # the whole game's running score
        assert torch.equal(plain["game_over"], plain["done"]) and torch.equal(ep["game_over"], plain["done"])
        life = ep["terminated"] & ~ep["game_over"]
        lost_lives += int(life.sum())
        games += int(ep["game_over"].sum())
        assert not (plain["terminated"] & ~plain["game_over"]).any()
        for i in life.nonzero().reshape(-1).tolist():
            # the reset after a lost life hands back the frame the step ended on, and the score so far
            assert torch.equal(ep["after_reset"][i], ep["pixels"][i])
            assert float(ep["reset_return"][i]) == float(ep["episode_return"][i])
    assert lost_lives >= 4 and games >= 1
