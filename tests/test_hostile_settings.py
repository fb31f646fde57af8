"""Hostile settings: every number bounded where it is declared (finite, in range, an upper
bound the machine can honour), refused before a folder, lock or process is made, naming the
setting; a refusal leaves the disk as it was; every JSON written is standard JSON; and a
job's arithmetic does not depend on the executor that ran it."""

import json
import math
import os
import re
import time
from pathlib import Path

import pytest

from vep_torchrl import ExperimentConfig, PretrainConfig, TrainConfig
from vep_torchrl.cli import main
from vep_torchrl.data.schema import write_json_atomic
from vep_torchrl.experiment import check_steps, run_experiment

# the last test starts an embedded Ray: one at a time, on one pytest-xdist worker (make test)
pytestmark = pytest.mark.xdist_group("ray")


def usable_cpus() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


def _listing(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


def _strict(text: str):
    """``text`` parsed as standard JSON: NaN and Infinity refused."""
    def refuse(constant):
        raise AssertionError(f"not standard JSON: {constant}")
    return json.loads(text, parse_constant=refuse)


# -- 1. every number bounded, naming the setting ------------------------------------------------


@pytest.mark.parametrize("override, message", [
    ("threads=100000", f"threads is at most {usable_cpus()} (the {usable_cpus()} CPU(s) this process may use"),
    ("loss.margin=nan", "loss.margin must be a number, got 'nan' (str)."),
    ("loss.margin=.inf", "loss.margin must be a finite number, got inf."),
    ("loss.margin=.nan", "loss.margin must be a finite number, got nan."),
    ("augment={kind: shift, pad: .nan}", "augment.pad) is a whole number of pixels from 1 to 1024, got nan."),
    ("augment={kind: shift, pad: 100000}", "augment.pad) is a whole number of pixels from 1 to 1024"),
    ("encoder.embed_dim=1000000000", "encoder.embed_dim is at most 65,536, got 1000000000."),
    ("steps=1000000000000000", "steps is at most 1,000,000,000"),
    ("optimizer.lr=.inf", "optimizer.lr must be a finite number > 0, got inf."),
    ("probe={every: 5, triplets: 1000000000000}", "probe.triplets is at most 10,000,000"),
    ("collapse_spread=.nan", "collapse_spread must be in (0, 1) (a ratio to the starting spread), got nan."),
])
def test_pretraining_numbers_are_bounded_and_refused_before_the_folder(small_toy, tmp_path, capsys, override, message):
    run = tmp_path / "run"
    assert main(["pretrain", f"dataset={small_toy}", f"run_dir={run}", "steps=2", "batch_size=8", "device=cpu", override]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not run.exists() and _listing(tmp_path) == []


@pytest.mark.parametrize("override, message", [
    ("threads=100000", "threads is at most"),
    ("ppo.num_envs=1000000", "ppo.num_envs is at most 4,096"),
    ("ppo.total_frames=1000000000000000", "ppo.total_frames is at most"),
    ("ppo.lr=.nan", "ppo.lr must be a finite number > 0, got nan."),
    ("encoder_arch.embed_dim=1000000000", "encoder_arch.embed_dim must be an integer in [1, 65,536]"),
    ("seed=-1", "seed must be an integer in [0, "),
    ("eval_max_steps=100000000000", "eval_max_steps is at most"),
])
def test_train_numbers_are_bounded(tmp_path, capsys, override, message):
    run = tmp_path / "run"
    assert main(["train", "env=toy:0", "encoder=e2e", f"run_dir={run}", "device=cpu", override]) == 2
    assert message in capsys.readouterr().err
    assert not run.exists()


@pytest.mark.parametrize("override, message", [
    ("seeds=[0, -3]", "seeds[1] must be an integer in [0, "),
    ("collect={policy: {kind: planner, horizon: 1000000000}}", "a planner's horizon is a whole number of agent steps from 1 to 10,000"),
    ("collect={policy: {kind: mixture, components: [{kind: random}, {kind: sticky}], weights: [1.0e308, 1.0e308]}}",
     "a mixture needs one finite, non-negative weight per component"),
    ("collect={policy: {kind: mixture, components: [{kind: random}, {kind: sticky}], weights: [.inf, 1]}}",
     "collect.policy.weights[0] must be a finite number, got inf."),
    ("collect.num_envs=100000", "collect.num_envs must be an integer in [1, 4,096]"),
    ("diagnostics.frames_per_task=-3", "diagnostics.frames_per_task must be an integer in [10, "),
    ("ray.num_cpus=1000000", "ray.num_cpus is at most 4,096"),
    ("ray.resources={train: {cpus: 100000}}", "ray.resources.train.cpus is at most 4,096"),
    ("ray.resources={train: {cpus: 1000}}", "ray.resources.train.cpus is at most"),
    ("ray.resources={train: {memory_gb: .inf}}", "ray.resources.train.memory_gb must be a number >= 0, got inf."),
])
def test_experiment_numbers_are_refused_with_nothing_left_behind(tmp_path, capsys, override, message):
    before = _listing(tmp_path)
    run = tmp_path / "exp"
    assert main(["experiment", f"run_dir={run}", override]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert _listing(tmp_path) == before  # no folder, .lock, chunks/ or experiment.json


def test_a_planner_horizon_of_a_billion_is_refused_by_vep_collect_before_the_folder(tmp_path, capsys):
    for policy in ("{kind: planner, horizon: 1000000000}",
                   "{kind: mixture, components: [{kind: random}, {kind: sticky}], weights: [1.0e308, 1.0e308]}"):
        assert main(["collect", str(tmp_path / "d"), "--games", "Phoenix", "--frames", "10", "--policy", policy]) == 2
        assert "error:" in capsys.readouterr().err
        assert _listing(tmp_path) == []


@pytest.mark.parametrize("args, message", [
    (["--frames-per-task", "-3"], "argument --frames-per-task: must be an integer in [10, 10,000,000], got '-3'"),
    (["--frames-per-task", "0"], "argument --frames-per-task: must be an integer in [10, 10,000,000], got '0'"),
    (["--triplets", "-5"], "argument --triplets: must be an integer in [0, 10,000,000], got '-5'"),
    (["--v-thresh", "nan"], "argument --v-thresh: must be a finite number in (0, 1), got 'nan'"),
    (["--seed", "inf"], "argument --seed: invalid int value: 'inf'"),
    (["--seed", "-1"], "argument --seed: must be an integer in [0, "),
])
def test_vep_evaluate_numbers_are_bounded(small_toy, tmp_path, capsys, args, message):
    out = tmp_path / "out"
    assert main(["evaluate", str(tmp_path / "enc"), str(small_toy), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize("args, message", [
    (["--frames", "0"], "argument --frames: must be an integer in [1, "),
    (["--envs", "100000"], "argument --envs: must be an integer in [1, 4,096]"),
    (["--gamma", "nan"], "argument --gamma: must be a finite number in [0, 1]"),
    (["--sticky-actions", "inf"], "argument --sticky-actions: must be a finite number in [0, 1]"),
])
def test_vep_collect_numbers_are_bounded(tmp_path, capsys, args, message):
    assert main(["collect", str(tmp_path / "d"), *args]) == 2
    assert message in capsys.readouterr().err
    assert _listing(tmp_path) == []


def test_the_config_classes_refuse_nan_and_inf_anywhere():
    with pytest.raises(ValueError, match=re.escape("loss.temperature must be a finite number, got nan.")):
        PretrainConfig.load(None, ["method=vep_infonce", "loss.temperature=.nan"])
    with pytest.raises(ValueError, match=re.escape("env_kwargs.track must be a finite number, got inf.")):
        TrainConfig.load(None, ["env=toy:0", "env_kwargs.track=.inf"])
    with pytest.raises(ValueError, match=re.escape("train.ppo.gamma must be a finite number, got nan.")):
        ExperimentConfig.load(None, ["train.ppo.gamma=.nan"])


def test_an_unreachable_ray_address_fails_within_seconds_naming_it_and_leaves_nothing(tmp_path, capsys):
    pytest.importorskip("ray")
    run = tmp_path / "exp"
    started = time.monotonic()
    code = main(["experiment", "executor=ray", "ray.address=127.0.0.1:9", f"run_dir={run}"])
    err = capsys.readouterr().err
    assert code == 1 and time.monotonic() - started < 30
    assert "no Ray cluster answers at ray.address '127.0.0.1:9'" in err and err.count("\n") == 1
    assert not run.exists()


# -- 3. reports are strict JSON -------------------------------------------------------------------


def test_every_json_written_is_standard_with_null_for_nan(tmp_path):
    import numpy as np

    from vep_torchrl.data.schema import strict_json

    write_json_atomic(tmp_path / "a.json", {"a": math.nan, "b": [math.inf, -math.inf, 1.5], "c": np.float32("nan")})
    assert _strict((tmp_path / "a.json").read_text()) == {"a": None, "b": [None, None, 1.5], "c": None}
    assert _strict(strict_json({"x": float("nan")})) == {"x": None}


def _fake_experiment(root: Path, metrics: dict | str) -> Path:
    config = ExperimentConfig.load(None, ["methods=[random]", "seeds=[0]", f"run_dir={root}"])
    root.mkdir()
    (root / "experiment.json").write_text(json.dumps({"config": config.to_dict()}))
    run = root / "train" / "random" / "Phoenix" / "seed_0"
    run.mkdir(parents=True)
    (run / "metrics.json").write_text(metrics if isinstance(metrics, str) else json.dumps(metrics))
    return run / "metrics.json"


def test_a_one_seed_report_writes_null_for_its_interval_with_the_reason(tmp_path, capsys):
    root = tmp_path / "exp"
    _fake_experiment(root, {"curve": [{"frames": 128, "mean_return": None}, {"frames": 256, "mean_return": 2.0}],
                            "evaluations": [], "frames": 256})
    assert main(["report", str(root)]) == 0
    report = _strict((root / "report" / "report.json").read_text())
    cell = report["cells"]["random/Phoenix"]
    assert cell["ci95"] is None and "needs two or more" in cell["ci95_note"] and cell["mean"] == 2.0
    assert report["threads"]["default"] == 1


@pytest.mark.parametrize("text, field", [
    ('{"curve": [{"frames": 128, "mean_return": true}], "evaluations": []}', "curve[0].mean_return"),
    ('{"curve": [{"frames": 128, "mean_return": Infinity}], "evaluations": []}', "curve[0].mean_return"),
    ('{"curve": [{"frames": "many", "mean_return": 1.0}], "evaluations": []}', "curve[0].frames"),
    ('{"curve": [], "evaluations": [{"frames": 1, "mean_return": false}]}', "evaluations[0].mean_return"),
])
def test_vep_report_refuses_non_numbers_naming_the_file_and_field(tmp_path, capsys, text, field):
    path = _fake_experiment(tmp_path / "exp", text)
    assert main(["report", str(tmp_path / "exp")]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and f"{field} must be a finite number" in err
    assert not (tmp_path / "exp" / "report").exists()


# -- 4. the same numbers under either executor ------------------------------------------------------


#: four PPO runs (two seeds of two methods, one pretrained) of 256 frames
GRID = [
    "train_games=[SpaceInvaders]", "test_games=[Phoenix]", "methods=[vep, random]", "seeds=[0, 1]",
    "collect={frames_per_game: 200, num_envs: 2, chunk_frames: 100}",
    "pretrain={steps: 4, batch_size: 8, checkpoint_every: 2, log_every: 2}",
    "train={ppo: {num_envs: 2, frames_per_batch: 128, total_frames: 256, collector_workers: 0}, eval_episodes: 1, "
    "eval_max_steps: 20}",
    "diagnostics={}",
]


def test_report_json_is_the_same_byte_for_byte_under_local_and_ray(tmp_path, capsys):
    ray = pytest.importorskip("ray")
    if ray.is_initialized():
        ray.shutdown()
    run = tmp_path / "run"
    config = ExperimentConfig.load(None, [*GRID, f"run_dir={run}"])
    check_steps(config, run)
    run_experiment(config)  # executor local: no thread adjustment on either side
    local = (run / "report" / "report.json").read_bytes()
    os.rename(run, tmp_path / "local")
    run_experiment(ExperimentConfig.load(None, [*GRID, "executor=ray", "ray.num_cpus=2", f"run_dir={run}"]))
    capsys.readouterr()
    assert not ray.is_initialized()
    remote = (run / "report" / "report.json").read_bytes()
    assert _strict(remote.decode())["threads"]["default"] == 1
    assert remote == local


def test_a_frame_stack_longer_than_every_episode_is_refused_naming_the_longest(small_toy, tmp_path, capsys):
    from vep_torchrl import OfflineDataset

    longest = int(OfflineDataset.load(small_toy).data["episode"].bincount().max())
    assert longest < 64  # the bound of frame_stack: this stack is allowed, and longer than every episode
    run = tmp_path / "run"
    argv = ["pretrain", f"dataset={small_toy}", f"run_dir={run}", "steps=1", "batch_size=8", "device=cpu", "threads=1"]
    assert main([*argv, f"frame_stack={longest + 1}"]) == 2
    err = capsys.readouterr().err
    assert f"frame_stack={longest + 1} is longer than every episode of {small_toy} (the longest has {longest} frames)" in err
    assert err.count("\n") == 1 and not run.exists()
