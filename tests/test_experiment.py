"""The experiment runner (skips finished steps, resumes interrupted ones) and the report's statistics."""

import json
import math

import numpy as np
import pytest
import torch

from vep_torchrl.cli import main
from vep_torchrl.experiment import ExperimentConfig, check_steps, experiment_graph
from vep_torchrl.report import confidence_interval, make_report, t_quantile_975


@pytest.mark.parametrize("df", [1, 2, 4, 9, 29, 30, 31, 60])
def test_t_quantiles_match_a_numerical_integration_of_the_t_density(df):
    t = np.linspace(0.0, t_quantile_975(df), 200_001)
    log_c = math.lgamma((df + 1) / 2) - math.lgamma(df / 2) - 0.5 * math.log(df * math.pi)
    density = np.exp(log_c - (df + 1) / 2 * np.log1p(t**2 / df))
    mass = np.sum((density[1:] + density[:-1]) / 2 * np.diff(t))  # P(0 < T < q)
    assert abs(mass - 0.475) < 2e-5


def test_confidence_intervals_by_hand():
    mean, half, n = confidence_interval([100.0, 200.0, 300.0])
    assert (mean, n) == (200.0, 3) and half == pytest.approx(4.3027 * 100 / math.sqrt(3))
    mean, half, n = confidence_interval([5.0, float("nan")])
    assert (mean, n) == (5.0, 1) and math.isnan(half)
    assert confidence_interval([])[2] == 0


def _fake_run(root, method, game, seed, final, curve, episodes=None):
    run = root / "train" / method / game / f"seed_{seed}"
    run.mkdir(parents=True)
    metrics = {"curve": [{"frames": f, "mean_return": r} for f, r in curve], "evaluations": [{"frames": curve[-1][0], "mean_return": final, "episodes": 2}]}
    if episodes is not None:
        metrics.update(episode_returns=episodes, frames=curve[-1][0])
    (run / "metrics.json").write_text(json.dumps(metrics))


def test_report_statistics_normalised_scores_and_sample_efficiency(tmp_path):
    config = ExperimentConfig(run_dir=str(tmp_path), train_games=["SpaceInvaders"], test_games=["Phoenix"], methods=["vep", "random"], seeds=[0, 1, 2])
    (tmp_path / "experiment.json").write_text(json.dumps({"config": config.to_dict()}))
    for seed, final in enumerate([100.0, 200.0, 300.0]):
        _fake_run(tmp_path, "vep", "Phoenix", seed, final, [(1000, float("nan")), (2000, 50.0 * (seed + 1)), (3000, final)])
    for seed in range(3):
        _fake_run(tmp_path, "random", "Phoenix", seed, 50.0, [(1000, 10.0), (2000, 20.0), (3000, 50.0)])
    _fake_run(tmp_path, "vep", "SpaceInvaders", 0, 400.0, [(1000, 400.0), (2000, 400.0)])
    report = make_report(tmp_path)
    vep = report["cells"]["vep/Phoenix"]
    assert vep["mean"] == 200.0 and vep["ci95"] == pytest.approx(4.3027 * 100 / math.sqrt(3))
    assert vep["normalized"] == pytest.approx(200.0 / 4900.0) and vep["split"] == "out-of-distribution"
    # 80% of the best final (vep's 200) is 160; the curves (after the NaN) are seed 0: 50, 100 (never),
    # seed 1: 100, 200 (at 3000), seed 2: 150, 300 (at 3000)
    assert vep["frames_to_reach"] == {"fraction": 0.8, "threshold": 160.0, "mean": 3000.0, "reached": 2, "of": 3}
    assert report["cells"]["random/Phoenix"]["frames_to_reach"]["reached"] == 0
    assert report["cells"]["vep/SpaceInvaders"]["split"] == "in-distribution" and report["cells"]["vep/SpaceInvaders"]["ci95"] is None  # one seed: null
    md = (tmp_path / "report" / "report.md").read_text()
    assert "## In-distribution games" in md and "## Out-of-distribution games" in md and "Smoke scale" in md
    assert "| vep | 200.0 ± 248.4 (0.04); 3000 frames |" in md
    assert "| random | 50.0 ± 0.0 (0.01); not reached |" in md
    curve = report["curves"]["vep/Phoenix"]
    assert curve["frames"][0] == 2000 and curve["mean"][-1] == pytest.approx(200.0)  # NaN points dropped
    for name in ("curves.png", "finals.png"):
        assert (tmp_path / "report" / name).read_bytes()[:4] == b"\x89PNG"
    assert json.loads((tmp_path / "report" / "report.json").read_text())["methods"] == ["vep", "random"]


TINY = [
    "train_games=[SpaceInvaders, DemonAttack]", "test_games=[Phoenix]", "methods=[vep, random]", "seeds=[0]",
    "collect={frames_per_game: 300, num_envs: 2, chunk_frames: 100}",
    "pretrain={steps: 4, batch_size: 8, checkpoint_every: 2, log_every: 2}",
    "train={ppo: {num_envs: 2, frames_per_batch: 128, total_frames: 256, collector_workers: 0}, eval_episodes: 1, eval_max_steps: 20, checkpoint_every: 128}",
    "diagnostics={frames_per_game: 150, frames_per_task: 60}",
]


def test_the_runner_skips_finished_steps_and_resumes_an_interrupted_one(tmp_path, capsys):
    args = ["experiment", *TINY, f"run_dir={tmp_path}"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "[collect] SpaceInvaders, DemonAttack" in first and "[pretrain] vep" in first and "| vep |" in first
    assert (tmp_path / "pretrain" / "vep" / "encoder").exists() and not (tmp_path / "pretrain" / "random").exists()
    assert not list((tmp_path / "pretrain" / "vep").glob("seed_*"))  # pretrain_per_seed is off: one encoder per method
    assert "## Encoder diagnostics (held-out data)" in first and "| random |" in first.split("Encoder diagnostics")[1]
    health = first.split("## Pretraining health")[1].split("##")[0]
    summary = json.loads((tmp_path / "pretrain" / "vep" / "summary.json").read_text())
    assert f"| vep | {'yes' if summary['collapse']['collapsed'] else 'no'}" in health and "| off | off |" in health
    diagnostics = json.loads((tmp_path / "diagnostics" / "diagnostics.json").read_text())
    assert set(diagnostics["encoders"]) == {"vep", "random"} and diagnostics["fit_tasks"] == ["SpaceInvaders", "DemonAttack"]
    assert (tmp_path / "diagnostics" / "tsne.png").exists()
    interrupted = tmp_path / "train" / "random" / "Phoenix" / "seed_0" / "metrics.json"
    interrupted.unlink()  # its checkpoints stay, as after a kill before the end
    assert main(args) == 0
    second = capsys.readouterr().out
    assert second.count("done, skipped") == 4  # collect, pretrain vep, diagnostics, train vep
    assert "[train] random on Phoenix, seed 0" in second and "resuming" in second
    assert interrupted.exists()
    changed = [a if not a.startswith("pretrain=") else "pretrain={steps: 8, batch_size: 8}" for a in args]
    assert main(changed) == 2
    assert "was run with other settings (pretrain was" in capsys.readouterr().err


def _per_seed(tmp_path, *overrides):
    return ExperimentConfig.load(None, ["train_games=[SpaceInvaders]", "test_games=[Phoenix]", "methods=[vep, tcn, random, e2e]",
                                        "seeds=[0, 1]", "pretrain_per_seed=true", *overrides, f"run_dir={tmp_path}"])


def test_per_seed_pretraining_gives_each_seed_its_own_pretraining_job(tmp_path):
    graph = experiment_graph(_per_seed(tmp_path))
    deps = {job.name: list(job.deps) for job in graph}
    pretrains = [f"pretrain/{m}/seed_{s}" for m in ("vep", "tcn") for s in (0, 1)]
    assert [n for n in deps if n.startswith("pretrain/")] == pretrains and all(deps[n] == ["values"] for n in pretrains)
    assert [(graph[n].kwargs["method"], graph[n].kwargs["seed"]) for n in pretrains] == [("vep", 0), ("vep", 1), ("tcn", 0), ("tcn", 1)]
    assert deps["diagnostics"] == ["heldout", *pretrains]
    assert deps["train/vep/Phoenix/seed_1"] == ["pretrain/vep/seed_1"] and deps["train/tcn/Phoenix/seed_0"] == ["pretrain/tcn/seed_0"]
    assert deps["train/random/Phoenix/seed_1"] == deps["train/e2e/Phoenix/seed_0"] == []
    grown = experiment_graph(_per_seed(tmp_path, "seeds=[0, 1, 2]")).names
    assert "pretrain/vep/seed_2" in grown and "train/vep/Phoenix/seed_2" in grown


def test_check_steps_builds_every_per_seed_pretraining(tmp_path, monkeypatch):
    steps = []
    monkeypatch.setattr("vep_torchrl.experiment.config._check_devices", steps.extend)
    check_steps(_per_seed(tmp_path), tmp_path)
    pretrain = [(c.method, c.seed, c.run_dir) for section, c in steps if section == "pretrain"]
    assert pretrain == [(m, s, str(tmp_path / "pretrain" / m / f"seed_{s}")) for m in ("vep", "tcn") for s in (0, 1)]
    train = {(c.env, c.seed): c.encoder for section, c in steps if section == "train" and c.encoder not in ("random", "e2e")}
    assert train[("atari:Phoenix", 1)] in {str(tmp_path / "pretrain" / m / "seed_1" / "encoder") for m in ("vep", "tcn")}
    with pytest.raises(ValueError, match=r"pretrain \(vep, seed 0\): unknown config key\(s\) \['stepz'\]"):
        check_steps(_per_seed(tmp_path, "pretrain.stepz=5"), tmp_path)


def test_per_seed_pretraining_trains_diagnoses_and_reports_each_seeds_encoder(tmp_path, capsys):
    from vep_torchrl.models import load_encoder

    args = ["experiment", *[a if a != "seeds=[0]" else "seeds=[0, 1]" for a in TINY], "pretrain_per_seed=true", f"run_dir={tmp_path}"]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "[pretrain] vep, seed 1 -> " in first and not (tmp_path / "pretrain" / "vep" / "config.json").exists()
    runs = [tmp_path / "pretrain" / "vep" / f"seed_{s}" for s in (0, 1)]
    assert [json.loads((r / "config.json").read_text())["config"]["seed"] for r in runs] == [0, 1]
    weights = [load_encoder(r / "encoder").state_dict() for r in runs]
    assert any(not torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    for seed in (0, 1):
        ppo = json.loads((tmp_path / "train" / "vep" / "Phoenix" / f"seed_{seed}" / "config.json").read_text())["config"]
        assert ppo["encoder"] == str(runs[seed] / "encoder") and ppo["seed"] == seed
        assert json.loads((tmp_path / "train" / "random" / "Phoenix" / f"seed_{seed}" / "config.json").read_text())["config"]["encoder"] == "random"
    diagnostics = json.loads((tmp_path / "diagnostics" / "diagnostics.json").read_text())
    assert set(diagnostics["encoders"]) == {"vep/seed_0", "vep/seed_1", "random"}
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert list(report["pretraining"]) == ["vep/seed_0", "vep/seed_1"]
    health = first.split("## Pretraining health")[1].split("##")[0]
    assert "| vep/seed_0 |" in health and "| vep/seed_1 |" in health
    assert main(args) == 0
    second = capsys.readouterr().out
    assert second.count("done, skipped") == 8 and "resuming" not in second and ": running" not in second  # collect, 2 pretrain, diagnostics, 4 PPO
    assert main([a if a != "pretrain_per_seed=true" else "pretrain_per_seed=false" for a in args]) == 2
    assert "was run with other settings (pretrain_per_seed was True, now False), and those steps have begun" in capsys.readouterr().err


def test_seeds_added_to_a_diagnosed_run_are_diagnosed_with_the_others_on_the_same_frames(tmp_path, capsys):
    one = ["experiment", *TINY, "pretrain_per_seed=true", f"run_dir={tmp_path}"]
    assert main(one) == 0
    file = tmp_path / "diagnostics" / "diagnostics.json"
    before = json.loads(file.read_text())["encoders"]
    assert set(before) == {"vep/seed_0", "random"}
    capsys.readouterr()
    assert main([a if a != "seeds=[0]" else "seeds=[0, 1]" for a in one]) == 0
    out = capsys.readouterr().out
    assert "[diagnostics] encoders on" in out and ": again, for the encoder(s) added since: vep/seed_1" in out
    after = json.loads(file.read_text())["encoders"]
    assert set(after) == {"vep/seed_0", "vep/seed_1", "random"}
    # the same held-out frames and encoders: the earlier figures come back unchanged
    assert after["vep/seed_0"] == before["vep/seed_0"] and after["random"] == before["random"]
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert set(report["diagnostics"]["encoders"]) == {"vep/seed_0", "vep/seed_1", "random"}


def test_the_report_orders_per_seed_pretrainings_by_method_then_seed(tmp_path):
    from vep_torchrl.report import _pretrain_summaries

    for name in ("vep/seed_10", "vep/seed_2", "tcn", "vep/seed_0"):
        (tmp_path / name).mkdir(parents=True)
        (tmp_path / name / "summary.json").write_text("{}")
    assert [name for name, _ in _pretrain_summaries(tmp_path)] == ["tcn", "vep/seed_0", "vep/seed_2", "vep/seed_10"]


def test_behaviour_agents_are_trained_per_game_and_play_the_data(tmp_path, capsys):
    agent = "{ppo: {num_envs: 2, frames_per_batch: 64, total_frames: 128, minibatch: 32, collector_workers: 0}, checkpoint_every: 64, keep_checkpoints: 3, eval_episodes: 1, eval_max_steps: 50, encoder_arch: {class: ConvEncoder, embed_dim: 8}}"
    policy = ("{kind: mixture, components: [{kind: epsilon_greedy, run: behaviour, epsilon: 0.05}, "
              "{kind: epsilon_greedy, run: behaviour, checkpoint: 64, epsilon: 0.05}, {kind: random}], weights: [1, 1, 1]}")
    args = ["experiment", "train_games=[SpaceInvaders]", "test_games=[Phoenix]", "methods=[random]", "seeds=[0]",
            f"collect={{frames_per_game: 300, num_envs: 2, chunk_frames: 100, policy: {policy}}}", f"behaviour={agent}",
            "train={ppo: {num_envs: 2, frames_per_batch: 64, total_frames: 64, minibatch: 32, collector_workers: 0}, eval_episodes: 1, eval_max_steps: 20}",
            "diagnostics={}", f"run_dir={tmp_path}"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "[behaviour] agent for SpaceInvaders" in out and "[behaviour] agent for Phoenix" not in out
    agent_dir = tmp_path / "behaviour" / "SpaceInvaders"
    assert json.loads((agent_dir / "config.json").read_text())["config"]["env"] == "atari:SpaceInvaders"
    meta = json.loads((tmp_path / "data" / "metadata.json").read_text())
    played = meta["extra"]["policy"]["components"]
    assert played[0]["run"] == played[1]["run"] == str(tmp_path / "behaviour" / "{task}") and played[1]["checkpoint"] == 64
    assert main(args) == 0 and "[behaviour] agent for SpaceInvaders -> " in (o := capsys.readouterr().out) and "done, skipped" in o
    no_agents = [a for a in args if not a.startswith("behaviour=")] + [f"run_dir={tmp_path / 'x'}"]
    assert main(no_agents) == 2
    assert "a policy plays with `run: behaviour` but no behaviour agents are trained" in capsys.readouterr().err


@pytest.mark.parametrize(
    "override, message",
    [
        ("methods=[vep, dqn]", "unknown method(s) ['dqn']"),
        ("test_games=[Pong]", "'Pong' is not in the Atari shooter suite"),
        ("train={encoder: e2e}", "train.encoder is set by the runner"),
        ("seeds=[]", "seeds must be a non-empty list"),
    ],
)
def test_experiment_config_errors(tmp_path, capsys, override, message):
    assert main(["experiment", override, f"run_dir={tmp_path / 'x'}"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


#: collection played by behaviour agents, so that a behaviour section is one of the steps
_BEHAVIOUR = ["collect={policy: {kind: epsilon_greedy, run: behaviour, epsilon: 0.05}}", "behaviour={ppo: {total_frames: 64}}"]
_NO_CUDA = "and torch sees no CUDA GPU here"


@pytest.mark.parametrize("overrides, message", [
    (["pretrain={device: cuda}"], f"pretrain.device=cuda, {_NO_CUDA}"),
    (["train={device: 'cuda:1'}"], f"train.device=cuda:1, {_NO_CUDA}"),
    ([_BEHAVIOUR[0], "behaviour={ppo: {total_frames: 64}, device: cuda}"], f"behaviour.device=cuda, {_NO_CUDA}"),
    (["pretrain={amp: fp16}"], "pretrain.amp=fp16 (float16 with a gradient scaler) runs on CUDA GPUs only, and the device is cpu"),
    (["executor=ray", "ray.num_cpus=1", "train={device: cuda}"], f"train.device=cuda, {_NO_CUDA}"),  # embedded: this machine
])
def test_a_device_this_machine_lacks_is_refused_before_any_step_runs(tmp_path, capsys, monkeypatch, overrides, message):
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)  # a CPU machine, wherever the test runs
    assert main(["experiment", *overrides, f"run_dir={tmp_path / 'x'}"]) == 2
    err = capsys.readouterr().err
    assert message in err and ": use " in err  # devices.py's error, naming the experiment's key
    assert not (tmp_path / "x").exists()


def test_a_ray_clusters_devices_are_left_to_its_nodes(tmp_path, monkeypatch):
    monkeypatch.setattr("torch.cuda.is_available", lambda: False)
    local = ExperimentConfig.load(None, [*_BEHAVIOUR, "pretrain={device: cuda}", f"run_dir={tmp_path}"])
    with pytest.raises(ValueError, match=f"pretrain.device=cuda, {_NO_CUDA}"):
        check_steps(local, tmp_path)
    cluster = ExperimentConfig.load(None, [*_BEHAVIOUR, "pretrain={device: cuda}", "executor=ray", "ray.address=auto",
                                           f"run_dir={tmp_path}"])
    check_steps(cluster, tmp_path)  # this machine need not have the nodes' GPUs


def test_a_navigation_experiment_runs_end_to_end(tmp_path, capsys):
    args = [
        "experiment", "benchmark=nav", "train_games=[WallStreet, UnionSquare]", "test_games=[cmu]", "methods=[vep, random]",
        "seeds=[0]", "collect={frames_per_city: 300, chunk_frames: 200, policy: {kind: route, length: [1, 150]}}",
        "pretrain={steps: 4, batch_size: 8, checkpoint_every: 2, log_every: 2}",
        "train={ppo: {num_envs: 2, frames_per_batch: 128, total_frames: 256, collector_workers: 0}, eval_episodes: 1, eval_max_steps: 20}",
        "diagnostics={frames_per_game: 150, frames_per_task: 60}", f"run_dir={tmp_path}",
    ]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "[collect] WallStreet, UnionSquare" in out and "[train] vep on CMU, seed 0" in out and "| vep |" in out
    config = json.loads((tmp_path / "train" / "vep" / "CMU" / "seed_0" / "config.json").read_text())
    assert config["config"]["env"] == "nav:CMU" and config["resolved"]["ppo"]["extra_keys"] == ["odometry"]
    meta = json.loads((tmp_path / "data" / "metadata.json").read_text())
    assert [t["name"] for t in meta["tasks"]] == ["WallStreet", "UnionSquare"]
    held_out = json.loads((tmp_path / "eval_data" / "metadata.json").read_text())
    assert [t["name"] for t in held_out["tasks"]] == ["WallStreet", "UnionSquare", "CMU"]
    assert main(["experiment", "benchmark=nav", "train_games=[Gotham]", f"run_dir={tmp_path / 'x'}"]) == 2
    assert "unknown city 'Gotham'" in capsys.readouterr().err


def test_the_demo_config_is_valid_and_plays_a_snapshot_its_agents_keep():
    from vep_torchrl.cli import DEMO
    from vep_torchrl.rl.train import TrainConfig

    config = ExperimentConfig.load(None, list(DEMO))
    assert config.behaviour_games() == ["DemonAttack", "SpaceInvaders"]  # no agent for the target game
    agent = TrainConfig.from_dict({**TrainConfig().to_dict(), **config.behaviour, "env": "atari:SpaceInvaders"})
    batch, every = agent.ppo_config().frames_per_batch, agent.checkpoint_every
    snapshots = [c["checkpoint"] for c in config.collect_settings["policy"]["components"] if "checkpoint" in c]
    # checkpoints fall on whole batches: a snapshot is kept only where a multiple of checkpoint_every is one
    assert snapshots and all(s % batch == 0 and s % every == 0 and s < agent.ppo_config().total_frames for s in snapshots)


def test_the_health_table_gives_the_fraction_of_a_positive_ceiling_and_says_why_there_is_none():
    from vep_torchrl.report import _markdown

    def probe(r2, ceiling):
        return {"probe_r2": r2, "probe_state_ceiling": ceiling, "probe_r2_of_ceiling": r2 / ceiling if ceiling > 0 else float("nan")}

    report = {"run_dir": "r", "scale": "smoke", "cells": {}, "methods": ["vep", "tcn", "vr"], "games": [], "diagnostics": None,
              "pretraining": {"vep": {"collapse": {"collapsed": False}, "probe_first": probe(-0.06, 0.3), "probe_last": probe(0.15, 0.3)},
                              "tcn": {"collapse": {"collapsed": False}, "probe_first": probe(-0.06, -0.1), "probe_last": probe(0.06, -0.1)},
                              "vr": {"collapse": {}, "probe_first": {"probe_r2": 0.0}, "probe_last": {"probe_r2": 0.1}}}}
    health = _markdown(report, {"train_games": ["a"], "seeds": [0]}, {"a"}).split("## Pretraining health")[1]
    assert "| vep | no | -0.060 -> 0.150 | 0.50 of 0.300 |" in health
    tcn = next(line for line in health.splitlines() if line.startswith("| tcn |"))
    assert "| -0.060 -> 0.060 | none: the ceiling is -0.100 (too few episodes to read value even from the state) |" in tcn
    assert "| vr | not monitored | 0.000 -> 0.100 | no state |" in health


@pytest.mark.parametrize(("splits", "says"), [
    ({"vep": [0.30, 0.25, 0.35], "tcn": [0.20, 0.26, 0.10]}, "the probe R² of vep overlaps that of tcn: at this size the held-out probe does not rank them"),
    ({"vep": [0.30, 0.25, 0.35], "tcn": [0.20, 0.24, 0.10]}, "the probe R² of vep stays above every other encoder's"),
])
def test_the_held_out_table_gives_each_probes_range_over_episode_splits_and_whether_it_ranks_them(splits, says):
    from vep_torchrl.report import _markdown

    def encoder(r2s):
        return {"value_probe": {"r2_fit_tasks": r2s[0], "r2_unseen_tasks": 0.0, "r2_fit_tasks_splits": r2s, "r2_of_ceiling": r2s[0] / 0.5},
                "cross_task_alignment": {"mean_ratio": 0.9}, "task_identifiability": {"accuracy": 0.9, "chance": 0.5},
                "temporal_smoothness": {"ratio": 0.2}}

    diagnostics = {"fit_tasks": ["a"], "state_ceiling": {"available": True, "r2": 0.5}, "encoders": {n: encoder(r) for n, r in splits.items()}}
    report = {"run_dir": "r", "scale": "smoke", "cells": {}, "methods": ["vep", "tcn"], "games": [], "diagnostics": diagnostics, "pretraining": {}}
    held = _markdown(report, {"train_games": ["a"], "seeds": [0]}, {"a"}).split("## Encoder diagnostics")[1]
    assert "| vep | 0.300 (0.250..0.350) / 0.000 | 0.60 |" in held
    assert f"| tcn | 0.200 (0.100..{max(splits['tcn']):.3f}) / 0.000 | 0.40 |" in held
    assert f"Over 3 partitions of the held-out episodes, {says}." in held


def test_learning_figures_read_a_runs_training_episodes():
    from vep_torchrl.report import learning_figures

    rng = np.random.default_rng(0)
    ends = np.sort(rng.integers(1, 10_001, 200))
    returns = rng.normal(100, 30, 200)
    figures = learning_figures(list(zip(ends.tolist(), returns.tolist(), strict=True)), 10_000, windows=10)
    assert figures["episodes"] == 200 and figures["agent_steps"] == 10_000
    assert figures["auc"] == pytest.approx(returns.mean())
    assert figures["final_return"] == pytest.approx(returns[-20:].mean())  # the last 10% of the episodes
    for (edge, mean), lo in zip(figures["curve"], range(0, 10_000, 1000), strict=True):
        assert edge == lo + 1000
        assert mean == pytest.approx(returns[(ends > lo) & (ends <= lo + 1000)].mean())
    one = learning_figures([(5, 3.0)], 100)
    assert (one["auc"], one["final_return"], one["curve"]) == (3.0, 3.0, [[8.0, 3.0]])  # the window (4, 8] of 25
    with pytest.raises(ValueError, match="no training episode finished in 100 agent steps"):
        learning_figures([], 100)


def test_report_reward_over_training_bootstrap_intervals_and_sample_efficiency(tmp_path):
    from vep_torchrl.report import bootstrap_interval

    config = ExperimentConfig(run_dir=str(tmp_path), train_games=["SpaceInvaders"], test_games=["Phoenix"],
                              methods=["vep", "e2e", "random"], seeds=[0, 1, 2])
    (tmp_path / "experiment.json").write_text(json.dumps({"config": config.to_dict()}))
    # one episode per window of 40 steps (25 windows of 1000 steps): e2e's return climbs by 1 a
    # window, vep's by 2, random's stays at 5; seed s adds s to every return
    returns = {"e2e": lambda k: k, "vep": lambda k: 2 * k, "random": lambda k: 5}
    for method, ret in returns.items():
        for s in range(3):
            episodes = [[40 * k, ret(k) + s] for k in range(1, 26)]
            _fake_run(tmp_path, method, "Phoenix", s, 0.0, [(500, 0.0), (1000, 0.0)], episodes)
    for s in range(3):  # vep's pretrainings: a probe that rises with the seed, a ratio that falls
        run = tmp_path / "pretrain" / "vep" / f"seed_{s}"
        run.mkdir(parents=True)
        last = {"step": 10, "probe_r2": 0.1 * s, "probe_nn_ratio": 1.0 - 0.1 * s, "probe_triplet_acc": 0.5}
        (run / "summary.json").write_text(json.dumps({"collapse": {}, "probe": {"last": last, "curve": [last]}}))
    report = make_report(tmp_path)
    correlation = report["probe_correlation"]["Phoenix"]
    assert correlation["probe_r2"] == {"figure": "source R²", "rho": pytest.approx(1.0), "runs": 3}
    assert correlation["probe_nn_ratio"]["rho"] == pytest.approx(-1.0) and math.isnan(correlation["probe_triplet_acc"]["rho"])
    vep, e2e = report["cells"]["vep/Phoenix"], report["cells"]["e2e/Phoenix"]
    assert vep["auc"]["seeds"] == [26.0, 27.0, 28.0] and vep["auc"]["mean"] == 27.0
    assert e2e["final_return"]["seeds"] == [24.0, 25.0, 26.0]  # the last 3 of 25 episodes: 23, 24, 25 (+ s)
    assert 26.0 <= vep["auc"]["low"] <= 27.0 <= vep["auc"]["high"] <= 28.0
    assert (vep["auc"]["mean"], vep["auc"]["low"], vep["auc"]["high"]) == bootstrap_interval([26.0, 27.0, 28.0])
    # e2e's mean curve (k + 1) reaches its final 25 at window 24 (960 steps), vep's (2k + 1) at 12 (480);
    # random's (6) reaches its 6 at once (40), vep at window 3 (120)
    assert vep["sample_efficiency"]["e2e"] == {"target": 25.0, "steps": 480.0, "baseline_steps": 960.0, "ratio": 2.0}
    assert vep["sample_efficiency"]["random"]["ratio"] == pytest.approx(40 / 120)
    assert report["cells"]["random/Phoenix"]["sample_efficiency"]["e2e"] == {"target": 25.0, "steps": None,
                                                                             "baseline_steps": 960.0, "ratio": None}
    runs = {(r["method"], r["seed"]): r for r in report["runs"]}
    assert len(runs) == 9 and runs[("vep", 2)]["final_return"] == 2 * 24 + 2 and runs[("vep", 2)]["agent_steps"] == 1000
    md = (tmp_path / "report" / "report.md").read_text()
    assert "| Phoenix | vep | 3 | 27 [" in md and "| 2.00 | 0.33 |" in md and "| Phoenix | random | 3 |" in md
    mean, low, high = bootstrap_interval([5.0])
    assert mean == 5.0 and math.isnan(low) and math.isnan(high)


def test_rank_correlation_matches_scipy_with_ties():
    from scipy.stats import spearmanr

    from vep_torchrl.report import rank_correlation

    rng = np.random.default_rng(0)
    for _ in range(50):
        n = int(rng.integers(3, 12))
        x, y = rng.integers(0, 4, n).astype(float), rng.normal(size=n)  # x has ties
        expected = spearmanr(x, y).statistic
        got = rank_correlation(x, y)
        assert (math.isnan(got) and math.isnan(expected)) or got == pytest.approx(expected)
    assert math.isnan(rank_correlation([1, 2], [2, 1]))
    with pytest.raises(ValueError, match="two sequences of one length, got 3 and 2"):
        rank_correlation([1, 2, 3], [1, 2])


def test_the_reports_docstring_examples_run():
    import doctest

    import vep_torchrl.report

    result = doctest.testmod(vep_torchrl.report, optionflags=doctest.ELLIPSIS)
    assert result.attempted >= 4 and result.failed == 0
