"""``vep collect``: behaviour policies, valid datasets of whole episodes, interruption and resume."""

import functools
import json

import numpy as np
import pytest
import torch

from vep_torchrl.cli import main
from vep_torchrl.collect import collect_atari, make_policy
from vep_torchrl.data import OfflineDataset, OfflineDatasetWriter


def test_sticky_repeats_and_mixture_weights_over_many_draws():
    sticky = make_policy({"kind": "sticky", "repeat": 0.8}, 1000, np.random.default_rng(0))
    draws = np.stack([sticky.act(None) for _ in range(51)])
    same = float(np.mean(draws[1:] == draws[:-1]))
    assert abs(same - (0.8 + 0.2 / 6)) < 0.01  # a fresh draw repeats by chance 1 time in 6
    mix = make_policy({"kind": "mixture", "components": [{"kind": "random"}, {"kind": "sticky"}], "weights": [1, 3]},
                      4000, np.random.default_rng(1))
    mix.begin(np.ones(4000, dtype=bool))
    assert abs(mix.which.mean() - 0.75) < 0.03
    actions = mix.act(None)
    assert actions.min() >= 0 and actions.max() <= 5


@pytest.mark.parametrize("spec", [{"kind": "greedy"}, {"kind": "random", "eps": 0.1}, {"kind": "mixture", "components": [{"kind": "random"}], "weights": [-1]}])
def test_bad_policies_fail_before_anything_is_written(tmp_path, spec):
    with pytest.raises(ValueError, match=r"bad behaviour policy|one (finite, )?non-negative weight"):
        collect_atari(str(tmp_path / "d"), ["SpaceInvaders"], 100, policy=spec)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("policy", [
    {"kind": "random"},
    {"kind": "sticky", "repeat": 0.9},
    {"kind": "mixture", "components": [{"kind": "random"}, {"kind": "sticky", "repeat": 0.5}], "weights": [2, 1]},
])
def test_each_policy_writes_a_valid_dataset_of_whole_episodes(tmp_path, policy):
    collect_atari(str(tmp_path / "d"), ["SpaceInvaders"], 300, policy=policy, num_envs=2, seed=3)
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == []
    assert ds.task_names == ["SpaceInvaders"] and len(ds) >= 300
    td = ds.data
    assert "action" not in td.keys() and td["pixels"].shape[1:] == (1, 84, 84)
    assert bool(td["next", "done"][-1]) and td["next", "reward"].max() > 1  # unclipped scores
    assert td["state"].dtype == torch.uint8 and td["state"].shape == (len(ds), 128)  # the RAM beside each frame


def test_the_same_seed_collects_the_same_frames_rewards_and_ram(tmp_path):
    def collect(name, seed):
        collect_atari(str(tmp_path / name), ["Phoenix"], 300, policy={"kind": "sticky"}, num_envs=2, seed=seed,
                      sticky_actions=0.25)
        return OfflineDataset.load(tmp_path / name).data

    a, b, c = collect("a", 1), collect("b", 1), collect("c", 2)
    for key in ("pixels", "state", ("next", "reward"), ("next", "terminated"), "episode"):
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["state"][:100], c["state"][:100])
    assert (a["state"][1:] != a["state"][:-1]).any(-1).float().mean() > 0.9  # the RAM follows the game, frame by frame


def test_an_interrupted_collection_keeps_its_chunks_and_resume_finishes_it(tmp_path, crash_on_game):
    path = str(tmp_path / "d")
    crash_on_game("Phoenix")
    with pytest.raises(OSError, match="killed"):
        collect_atari(path, ["SpaceInvaders", "Phoenix"], 300, num_envs=2, chunk_frames=50)
    with pytest.raises(ValueError, match="is an unfinished dataset"):
        OfflineDataset.load(path)  # not finished: not loadable, but its chunks are on disk
    crash_on_game(None)
    with pytest.raises(FileExistsError, match="resume=True"):
        collect_atari(path, ["SpaceInvaders", "Phoenix"], 300, num_envs=2, chunk_frames=50)
    kept = sorted((tmp_path / "d" / "chunks").glob("chunk_*"))
    assert kept
    committed = OfflineDatasetWriter(path, ["SpaceInvaders", "Phoenix"], resume=True).committed_frames_per_task()
    assert committed[0] >= 300 and committed[1] == 0
    collect_atari(path, ["SpaceInvaders", "Phoenix"], 300, num_envs=2, chunk_frames=50, resume=True)
    ds = OfflineDataset.load(path)
    assert ds.validate() == []
    counts = torch.bincount(ds.data["task"], minlength=2).tolist()
    assert counts[0] == committed[0] and counts[1] >= 300  # the first game was not collected again
    episodes = ds.data["episode"]
    assert torch.equal(episodes.unique(), torch.arange(int(episodes.max()) + 1))  # ids stay unique across the resume


def test_vep_collect_prints_and_writes_the_summary(tmp_path, capsys):
    assert main(["collect", str(tmp_path / "d"), "--games", "DemonAttack", "--frames", "200", "--envs", "2"]) == 0
    out = capsys.readouterr().out
    assert "value histogram of DemonAttack" in out
    assert "frames/s" in out
    summary = json.loads((tmp_path / "d" / "collect_summary.json").read_text())
    assert summary["policy"] == {"kind": "random"} and summary["values"]["gamma"] == 0.95
    returns, ds = summary["returns"]["DemonAttack"], OfflineDataset.load(tmp_path / "d")
    rewards = ds.data["next", "reward"].reshape(-1).double()
    per_episode = torch.zeros(ds.num_episodes, dtype=torch.float64).index_add_(0, ds.data["episode"], rewards)
    assert returns["episodes"] == ds.num_episodes and returns["mean"] == pytest.approx(float(per_episode.mean()))
    assert (returns["min"], returns["max"]) == (float(per_episode.min()), float(per_episode.max()))
    assert summary["timing"]["frames_per_second"] == pytest.approx(len(ds) / summary["timing"]["seconds"])
    assert main(["collect", str(tmp_path / "e"), "--games", "Pong"]) == 2
    assert "'Pong' is not in the Atari shooter suite" in capsys.readouterr().err


@pytest.fixture(scope="module")
def agent_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("agent") / "run"
    assert main(["train", "env=atari:Phoenix", "encoder=random", f"run_dir={run}", "ppo.num_envs=2", "ppo.frames_per_batch=128",
                 "ppo.total_frames=128", "ppo.collector_workers=0", "eval_episodes=0", "encoder_arch.embed_dim=8"]) == 0
    return run


def test_a_trained_agent_acts_exactly_as_its_training_pipeline(agent_run):
    from torchrl.envs import ExplorationType, set_exploration_type

    from vep_torchrl.envs import AtariShooterEnv
    from vep_torchrl.rl import load_trained, make_pipeline

    ppo, _ = load_trained(agent_run)
    agent = make_policy({"kind": "epsilon_greedy", "run": str(agent_run), "epsilon": 0.0}, 2, np.random.default_rng(0))
    short = functools.partial(AtariShooterEnv, "Phoenix", max_episode_frames=800)  # truncated every 200 steps
    piped, raw = make_pipeline(short, 2, ppo.encoder, trainable=False, num_frames=4), short(2)
    piped.set_seed(5)
    raw.set_seed(5)
    td_p, td_r = piped.reset(), raw.reset()
    agent.begin(np.ones(2, dtype=bool))
    episodes_ended = 0
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(450):
            expected = ppo.actor(td_p)["action"]
            td_r["action"] = torch.from_numpy(agent.act(td_r["pixels"]))
            assert torch.equal(td_r["action"], expected)
            assert torch.equal(agent.stack.flatten(1), td_p["embedding_stack"])  # the same input to the head
            td_p, next_p = piped.step_and_maybe_reset(td_p)
            td_r, next_r = raw.step_and_maybe_reset(td_r)
            ended = td_r["next", "done"].reshape(2).numpy()
            agent.begin(ended)
            episodes_ended += int(ended.sum())
            td_p, td_r = next_p, next_r
    assert episodes_ended == 4  # the stacks were compared across resets too


def test_softmax_agent_collection_and_agent_errors(tmp_path, agent_run):
    collect_atari(str(tmp_path / "d"), ["Phoenix"], 200, policy={"kind": "softmax", "run": str(agent_run), "temperature": 2.0}, num_envs=2)
    assert OfflineDataset.load(tmp_path / "d").validate() == []
    with pytest.raises(ValueError, match=r"an epsilon_greedy policy.s epsilon must be a finite number in \[0.0, 1.0\] \(a probability\), got 2\."):
        make_policy({"kind": "epsilon_greedy", "run": str(agent_run), "epsilon": 2}, 1, np.random.default_rng(0))
    with pytest.raises(FileNotFoundError, match="is not a vep train run"):
        make_policy({"kind": "softmax", "run": str(tmp_path)}, 1, np.random.default_rng(0))


def test_agent_policies_pick_each_games_agent_and_snapshot(tmp_path, agent_run):
    game_dir = tmp_path / "agents"
    game_dir.mkdir()
    (game_dir / "Phoenix").symlink_to(agent_run, target_is_directory=True)  # the layout `run: .../{task}` expects
    spec = {"kind": "epsilon_greedy", "run": str(game_dir / "{task}"), "epsilon": 0.0, "checkpoint": 128}
    direct = make_policy({**spec, "run": str(agent_run)}, 2, np.random.default_rng(0), "Phoenix")
    templated = make_policy(spec, 2, np.random.default_rng(0), "Phoenix")
    pixels = torch.randint(0, 255, (2, 1, 84, 84), dtype=torch.uint8, generator=torch.Generator().manual_seed(0))
    for policy in (direct, templated):
        policy.begin(np.ones(2, dtype=bool))
    assert np.array_equal(direct.act(pixels), templated.act(pixels))
    with pytest.raises(ValueError, match="was trained on Phoenix, not on SpaceInvaders: use that game's agent"):
        make_policy({**spec, "run": str(agent_run)}, 1, np.random.default_rng(0), "SpaceInvaders")
    with pytest.raises(FileNotFoundError, match=r"no checkpoint at 64 frames; it keeps \[128\]"):
        make_policy({**spec, "checkpoint": 64}, 1, np.random.default_rng(0), "Phoenix")
    with pytest.raises(ValueError, match=r"names \{task\}, but no game is being played"):
        make_policy(spec, 1, np.random.default_rng(0))
    with pytest.raises(FileNotFoundError):  # checked for every game before anything is written
        collect_atari(str(tmp_path / "d"), ["Phoenix", "Assault"], 100, policy=spec, num_envs=2)
    assert not (tmp_path / "d").exists()


def test_sigkill_mid_collection_keeps_whole_episode_chunks_and_resume_completes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    from tensordict import TensorDict

    path = tmp_path / "d"
    args = ["collect", str(path), "--games", "SpaceInvaders", "Phoenix", "--frames", "2500", "--envs", "2", "--chunk-frames", "200"]
    proc = subprocess.Popen([sys.executable, "-m", "vep_torchrl.cli", *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while len(list((path / "chunks").glob("chunk_*"))) < 2 and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    chunks = sorted((path / "chunks").glob("chunk_*"))
    assert len(chunks) >= 2 and not (path / "metadata.json").exists()
    before = [TensorDict.load_memmap(c) for c in chunks]
    for td in before:  # every committed chunk is readable and holds whole episodes
        assert bool(td["next", "done"][-1]) and td["pixels"].shape[1:] == (1, 84, 84)
    assert main([*args, "--resume"]) == 0
    ds = OfflineDataset.load(path)
    assert ds.validate() == []
    assert (torch.bincount(ds.data["task"], minlength=2) >= 2500).all()
    kept = torch.cat([td["pixels"] for td in before])
    assert torch.equal(ds.data["pixels"][: len(kept)], kept)  # nothing committed before the kill was lost or rewritten


def test_collection_in_worker_processes_writes_a_valid_dataset(tmp_path):
    collect_atari(str(tmp_path / "d"), ["DemonAttack"], 400, num_envs=2, workers=2, seed=1)
    ds = OfflineDataset.load(tmp_path / "d")
    assert ds.validate() == [] and len(ds) >= 400
    assert ds.metadata.extra["workers"] == 2
    with pytest.raises(ValueError, match=r"workers must be >= 1 and divide num_envs \(2\), got 3"):
        collect_atari(str(tmp_path / "e"), ["DemonAttack"], 400, num_envs=2, workers=3)
