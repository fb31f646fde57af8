"""The probe studies' stage runner (examples/studies/probe_study.py) through the job graph: a
tiny study of two variants on toy data records the same results, in the same layout and
order, on the local executor as it did as a plain loop, and the same numbers on a real
local Ray."""

import argparse
import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from vep_torchrl import make_toy_dataset

# they start a local Ray cluster: one at a time, on one pytest-xdist worker (make test)
pytestmark = pytest.mark.xdist_group("ray")

STUDIES = Path(__file__).resolve().parents[1] / "examples" / "studies"


@pytest.fixture(scope="module")
def probe_study():
    spec = importlib.util.spec_from_file_location("probe_study", STUDIES / "probe_study.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["probe_study"] = module  # as the scripts import it (and Ray's by-value pickling needs)
    spec.loader.exec_module(module)
    yield module
    del sys.modules["probe_study"]


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "toy"
    make_toy_dataset(num_tasks=2, episodes_per_task=6, max_steps=40, track=8, size=36, seed=0, path=path).add_values(
        0.95, reset_on_reward=True)
    return path


def _study(probe_study, toy: Path, out: Path, monkeypatch, executor_args: list[str]) -> tuple[dict, list]:
    """Two variants x two seeds of 4 steps (the probe at steps 0, 2 and 4), recorded as the
    scripts record them; returns the results file's study and the order of the records."""
    out.mkdir(exist_ok=True)
    monkeypatch.setattr(probe_study, "PROBE", {"held_out": 0.3, "frames_per_task": 200})
    monkeypatch.setattr(probe_study, "STUDY_BATCH", 16)
    parser = argparse.ArgumentParser()
    probe_study.add_executor_args(parser)
    jobs = probe_study.Jobs.from_args(parser.parse_args(executor_args), out / "logs")
    store, order = probe_study.Results(out / "results.json"), []

    def record(name, seed, run):
        order.append((name, seed))
        store.merge(["study", name, str(seed)], run)

    probe_study.run_study(toy, None, out / "runs", ["random", "vep"], [0, 1], 4, 2, record, jobs)
    return json.loads((out / "results.json").read_text())["study"], order


def _numbers(study: dict) -> dict:
    """The study without its timings."""
    return {name: {seed: {k: v for k, v in run.items() if k != "seconds"} for seed, run in seeds.items()}
            for name, seeds in study.items()}


def test_a_study_runs_through_the_job_graph_locally_and_on_ray_to_the_same_results(probe_study, toy, tmp_path, monkeypatch):
    torch.set_num_threads(1)  # as each Ray job of one CPU: the same arithmetic (conftest restores it)
    local, order = _study(probe_study, toy, tmp_path / "local", monkeypatch, [])
    assert order == [("random", 0), ("vep", 0), ("random", 1), ("vep", 1)]  # seeds in turn, as the plain loop ran them
    assert list(local) == ["random", "vep"] and all(list(seeds) == ["0", "1"] for seeds in local.values())
    assert [p["step"] for p in local["vep"]["0"]["curve"]] == [0, 2, 4] and local["random"]["0"]["seconds"] == 0.0
    assert local["vep"]["0"]["last"] != local["vep"]["1"]["last"]  # the seed reaches the run
    assert (tmp_path / "local" / "runs" / "study_vep_seed1" / "summary.json").exists()
    assert not (tmp_path / "local" / "logs").exists()  # locally the output stays on the terminal
    rerun, order = _study(probe_study, toy, tmp_path / "local", monkeypatch, [])
    assert _numbers(rerun) == _numbers(local) and len(order) == 4  # finished runs are read back, not rerun

    pytest.importorskip("ray")
    on_ray, order = _study(probe_study, toy, tmp_path / "ray", monkeypatch, ["--executor", "ray", "--ray-num-cpus", "2"])
    assert _numbers(on_ray) == _numbers(local) and sorted(order) == sorted(
        [("random", 0), ("vep", 0), ("random", 1), ("vep", 1)])
    log = (tmp_path / "ray" / "logs" / "study" / "vep" / "seed_1.log").read_text()
    assert "== study/vep/seed_1: attempt 1, pid" in log and "1 thread(s)" in log


def test_a_cluster_needs_an_absolute_out(probe_study):
    parser = argparse.ArgumentParser()
    probe_study.add_executor_args(parser)
    args = parser.parse_args(["--executor", "ray", "--ray-address", "auto"])
    with pytest.raises(SystemExit, match="--out runs/x is relative, and the runs of a Ray cluster"):
        probe_study.Jobs.from_args(args, Path("runs/x/logs"))


def test_probe_splits_split_zero_is_the_online_probe_and_other_splits_score_other_episodes(probe_study, toy, tmp_path, monkeypatch):
    study, _ = _study(probe_study, toy, tmp_path, monkeypatch, [])
    trained = probe_study.probe_splits(toy, tmp_path / "runs" / "study_vep_seed0" / "encoder", 0)
    # split 0 partitions the held-out episodes as the online probe does, on the saved final encoder
    assert trained[0] == pytest.approx(study["vep"]["0"]["last"]["probe_r2"], abs=1e-6)
    for seed in (0, 1):  # the random encoder of each seed, drawn as random_encoder draws it
        assert probe_study.probe_splits(toy, None, seed)[0] == pytest.approx(study["random"][str(seed)]["last"]["probe_r2"], abs=1e-6)
    assert len(trained) == 4 and len(set(trained)) > 1  # the other splits score other episodes
