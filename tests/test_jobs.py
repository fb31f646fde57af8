"""The job graph and its executors: ordering and dependencies on plain jobs (exact), the
experiment's graph, and a real local Ray (two CPUs, one session for the module) running a
tiny grid in parallel to the local executor's numbers, retrying a job whose worker was
killed, and skipping the dependants of a job that always fails."""

import json
import os
import re
import signal
import sys
import threading
import time

import pytest
import torch

from vep_torchrl.cli import main
from vep_torchrl.envs import AtariShooterEnv
from vep_torchrl.experiment import ExperimentConfig, experiment_graph, run_experiment
from vep_torchrl.jobs import (
    JobGraph,
    JobsFailedError,
    LocalExecutor,
    RayExecutor,
    Resources,
    init_ray,
    raise_for_failures,
)

# they start a local Ray cluster: one at a time, on one pytest-xdist worker (make test)
pytestmark = pytest.mark.xdist_group("ray")


def _record(log: list, name: str) -> str:
    log.append(name)
    return name.upper()


def _diamond(log: list | None = None) -> JobGraph:
    """a -> (b, c) -> d, and e on its own."""
    graph, log = JobGraph(), [] if log is None else log
    graph.add("a", _record, {"log": log, "name": "a"})
    graph.add("b", _record, {"log": log, "name": "b"}, deps=["a"])
    graph.add("c", _record, {"log": log, "name": "c"}, deps=["a"])
    graph.add("d", _record, {"log": log, "name": "d"}, deps=["b", "c"])
    graph.add("e", _record, {"log": log, "name": "e"})
    return graph


def test_the_graph_keeps_its_order_and_finds_ready_jobs_and_dependants():
    graph = _diamond()
    assert graph.names == ["a", "b", "c", "d", "e"]
    assert graph.ready(finished=set(), started=set()) == ["a", "e"]
    assert graph.ready(finished={"a"}, started={"a", "e"}) == ["b", "c"]
    assert graph.ready(finished={"a", "b"}, started={"a", "b", "c", "e"}) == []  # d waits for c
    assert graph.ready(finished={"a", "b", "c"}, started={"a", "b", "c", "e"}) == ["d"]
    assert graph.dependants("a") == ["b", "c", "d"] and graph.dependants("c") == ["d"] and graph.dependants("e") == []


def test_the_graph_refuses_unknown_dependencies_duplicates_and_names_outside_the_log_folder():
    graph = _diamond()
    with pytest.raises(ValueError, match=r"job 'f' depends on \['z'\], which are not in the graph yet"):
        graph.add("f", _record, deps=["a", "z"])
    with pytest.raises(ValueError, match="already has a job named 'b'"):
        graph.add("b", _record)
    for name in ("", "/abs", "train/../../x"):
        with pytest.raises(ValueError, match="a job's name is a relative path of its log"):
            graph.add(name, _record)


@pytest.mark.parametrize("spec, message", [
    ({"cpus": 0}, "ray.resources.train.cpus must be a number >= 1, got 0"),
    ({"gpus": "one"}, "ray.resources.train.gpus must be a number >= 0, got 'one'"),
    ({"memory_gb": -1}, "ray.resources.train.memory_gb must be a number >= 0, got -1"),
    ({"cores": 2}, r"unknown setting\(s\) \['cores'\]"),
])
def test_resources_name_the_bad_setting(spec, message):
    with pytest.raises(ValueError, match=message):
        Resources.from_dict(spec, "ray.resources.train")
    assert Resources.from_dict({"cpus": 2.5}, "x").threads == 2 and Resources().threads == 1


def test_ale_threads_follow_the_cpus_a_job_was_given_not_the_machines(monkeypatch):
    import ale_py.vector_env

    real, asked = ale_py.vector_env.AtariVectorEnv, []

    def recording(*args, **kwargs):
        asked.append(kwargs["num_threads"])
        return real(*args, **kwargs)

    monkeypatch.setattr(ale_py.vector_env, "AtariVectorEnv", recording)
    for threads, num_envs, explicit in ((1, 4, 0), (2, 4, 0), (3, 2, 0), (1, 4, 3)):
        torch.set_num_threads(threads)  # as a job's worker does from its CPUs (conftest restores it)
        AtariShooterEnv("Phoenix", num_envs, num_threads=explicit).close()
    assert asked == [1, 2, 2, 3]  # torch's threads, at most one per env; an explicit count wins


def test_the_local_executor_runs_in_graph_order_and_stops_at_a_failure():
    log, done = [], []
    # on_done sees each result before the next job starts
    results = LocalExecutor().run(_diamond(log), on_done=lambda r: done.append((r.name, r.value, list(log))))
    assert log == ["a", "b", "c", "d", "e"]
    assert done == [(n, n.upper(), log[: i + 1]) for i, n in enumerate(log)]
    assert [(r.name, r.status, r.value, r.attempts) for r in results.values()] == [
        (n, "ok", n.upper(), 1) for n in "abcde"]
    graph, log = JobGraph(), []
    graph.add("a", _record, {"log": log, "name": "a"})
    graph.add("b", _record, {"log": None, "name": "b"})  # None.append: fails
    graph.add("c", _record, {"log": log, "name": "c"})
    with pytest.raises(AttributeError, match="append"):
        LocalExecutor().run(graph)
    assert log == ["a"]


def test_the_experiment_graph_has_every_stage_with_the_dependencies_of_what_each_reads(tmp_path):
    policy = "{kind: mixture, components: [{kind: epsilon_greedy, run: behaviour, epsilon: 0.05}, {kind: random}], weights: [1, 1]}"
    config = ExperimentConfig.load(None, [
        f"run_dir={tmp_path}", "train_games=[SpaceInvaders]", "test_games=[Phoenix]", "methods=[vep, tcn, random]",
        "seeds=[0, 1]", f"collect={{policy: {policy}}}", "behaviour={ppo: {total_frames: 8192}}",
        f"diagnostics={{frames_per_game: 100, policy: {policy}}}"])
    graph = experiment_graph(config)
    deps = {job.name: list(job.deps) for job in graph}
    trains = [f"train/{m}/Phoenix/seed_{s}" for m in ("vep", "tcn", "random") for s in (0, 1)]
    assert list(deps) == ["behaviour/SpaceInvaders", "behaviour/Phoenix", "collect", "values", "pretrain/vep",
                          "pretrain/tcn", "heldout", "diagnostics", *trains, "report"]
    assert deps["collect"] == ["behaviour/SpaceInvaders"]  # only the source games' agents play the data
    assert deps["values"] == ["collect"] and deps["pretrain/vep"] == deps["pretrain/tcn"] == ["values"]
    assert deps["heldout"] == ["behaviour/SpaceInvaders", "behaviour/Phoenix"]
    assert deps["diagnostics"] == ["heldout", "pretrain/vep", "pretrain/tcn"]
    assert deps["train/vep/Phoenix/seed_1"] == ["pretrain/vep"] and deps["train/random/Phoenix/seed_0"] == []
    assert deps["report"] == ["diagnostics", *trains]
    train = graph["train/tcn/Phoenix/seed_1"]
    assert train.kwargs["config"] == config.to_dict() and (train.kwargs["method"], train.kwargs["seed"]) == ("tcn", 1)
    json.dumps([dict(job.kwargs) for job in graph])  # plain data: any process can be handed it


def test_executor_ray_without_ray_names_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    assert main(["experiment", "executor=ray", f"run_dir={tmp_path / 'x'}"]) == 1
    assert "executor: ray needs Ray, which is not installed: pip install 'vep-torchrl[ray]'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("override, message", [
    ("executor=dask", "executor must be 'local' or 'ray', got 'dask'"),
    ("ray.retries=-1", "ray.retries must be an integer >= 0, got -1"),
    ("ray.adress=auto", r"ray: unknown setting\(s\) \['adress'\]"),
    ("ray={address: auto, num_cpus: 4}", "ray.num_cpus sizes an embedded Ray"),
    ("ray.resources={trian: {cpus: 2}}", r"ray.resources: unknown stage 'trian'; the stages are \['behaviour'"),
])
def test_bad_executor_settings_name_the_setting(override, message):
    with pytest.raises(ValueError, match=message):
        ExperimentConfig.load(None, [override])


# -- a real local Ray -------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_session():
    pytest.importorskip("ray")
    ray = init_ray(num_cpus=2)
    yield ray
    ray.shutdown()


#: two PPO runs (one on a pretrained encoder) of 256 frames, checkpointed every 128
GRID = [
    "train_games=[SpaceInvaders]", "test_games=[Phoenix]", "methods=[vep, random]", "seeds=[0]",
    "collect={frames_per_game: 200, num_envs: 2, chunk_frames: 100}",
    "pretrain={steps: 4, batch_size: 8, checkpoint_every: 2, log_every: 2}",
    "train={ppo: {num_envs: 2, frames_per_batch: 128, total_frames: 256, collector_workers: 0}, eval_episodes: 1, "
    "eval_max_steps: 20, checkpoint_every: 128}",
    "diagnostics={}",
]


def _numbers(run) -> dict:
    report = json.loads((run / "report" / "report.json").read_text())
    return {"cells": report["cells"], "curves": report["curves"]}


def _kill_after_first_checkpoint(run, job: str, killed: list) -> None:
    """SIGKILL ``job``'s worker (its pid is in its log's first line) once the run has a
    complete checkpoint, so that the retry has one to resume from."""
    target = run / "train" / job.split("/", 1)[1] / "checkpoints"
    log = run / "logs" / f"{job}.log"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if any(target.glob("step_*/COMPLETE")) and log.exists():
            pid = int(log.read_text().split(" pid ")[1].split()[0])
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)
            return
        time.sleep(0.01)


def test_ray_runs_the_grid_two_at_a_time_retries_a_killed_job_and_matches_the_local_numbers(ray_session, tmp_path, capsys):
    # no thread adjustment: each job runs with the threads of its resources under either executor
    run_experiment(ExperimentConfig.load(None, [*GRID, f"run_dir={tmp_path / 'local'}"]))
    capsys.readouterr()
    run, killed = tmp_path / "ray", []
    job = "train/vep/Phoenix/seed_0"  # the end of the chain: train/random runs beside collect, values and pretrain
    killer = threading.Thread(target=_kill_after_first_checkpoint, args=(run, job, killed))
    killer.start()
    run_experiment(ExperimentConfig.load(None, [*GRID, "executor=ray", f"run_dir={run}"]))
    killer.join()
    out = capsys.readouterr().out
    assert _numbers(run) == _numbers(tmp_path / "local")
    assert len(killed) == 1 and f"{job}: attempt 1 failed (its worker process died" in out
    log = (run / "logs" / f"{job}.log").read_text()
    assert "attempt 2, pid" in log and "[train] vep on Phoenix, seed 0" in log.split("attempt 2, pid")[1]
    assert "resuming" in log.split("attempt 2, pid")[1]  # from the checkpoint the killed attempt made
    rows = {r["name"]: r for r in json.loads((run / "logs" / "summary.json").read_text())}
    assert list(rows) == ["collect", "values", "pretrain/vep", job, "train/random/Phoenix/seed_0", "report"]
    assert all(r["status"] == "ok" for r in rows.values()) and rows[job]["attempts"] == 2
    assert sum(r["attempts"] for r in rows.values()) == len(rows) + 1
    # at most two jobs at once on two CPUs, and two at once at some point
    spans = [(r["started_at"], r["started_at"] + r["seconds"]) for r in rows.values()]
    overlaps = [sum(a <= t < b for a, b in spans) for t, _ in spans]
    assert max(overlaps) == 2
    assert "| train/random/Phoenix/seed_0 | ok |" in out and f"| {job} | ok |" in out


def test_a_job_that_always_fails_is_reported_and_its_dependants_skipped(ray_session, tmp_path):
    graph = JobGraph()
    graph.add("first", json.loads, {"s": "[1]"})
    graph.add("broken", json.loads, {"s": "{"})  # always raises JSONDecodeError
    graph.add("after_broken", json.loads, {"s": "2"}, deps=["broken"])
    graph.add("after_that", json.loads, {"s": "3"}, deps=["after_broken"])
    graph.add("second", json.loads, {"s": "4"}, deps=["first"])
    done = []
    results = RayExecutor(tmp_path / "logs", retries=1).run(graph, on_done=lambda r: done.append((r.name, r.value)))
    assert sorted(done) == [("first", [1]), ("second", 4)]  # the jobs that finished well, each once
    assert {n: r.status for n, r in results.items()} == {
        "first": "ok", "broken": "failed", "after_broken": "skipped", "after_that": "skipped", "second": "ok"}
    assert results["first"].value == [1] and results["second"].value == 4
    broken = results["broken"]
    assert broken.attempts == 2 and broken.error.startswith("JSONDecodeError: Expecting property name")
    assert broken.log == str(tmp_path / "logs" / "broken.log")
    log = (tmp_path / "logs" / "broken.log").read_text()
    assert log.count("Traceback (most recent call last)") == 2 and "attempt 2 failed: JSONDecodeError" in log
    assert results["after_that"].error == "broken failed" and results["after_that"].attempts == 0
    with pytest.raises(JobsFailedError) as failure:
        raise_for_failures(results, "the grid", "the grid")
    assert str(failure.value) == (
        f"1 job(s) of the grid failed for good: broken ({broken.error.rstrip('.')}; log {broken.log}); not run, as they "
        "depend on them: after_broken, after_that. Fix the cause and run the grid again: the finished jobs are skipped.")
    raise_for_failures({"first": results["first"]}, "the grid", "the grid")  # nothing failed: nothing raised


def test_a_job_asking_for_more_than_the_cluster_has_is_refused_before_any_job_starts(ray_session, tmp_path):
    graph = JobGraph()
    graph.add("fits", json.loads, {"s": "1"}, resources=Resources(cpus=1))
    graph.add("train/vep/Phoenix/seed_0", json.loads, {"s": "2"}, resources=Resources(cpus=1, gpus=1))
    done = []
    with pytest.raises(ValueError, match=re.escape(
            "job train/vep/Phoenix/seed_0 needs 1 gpus, and the Ray cluster has 0: lower ray.resources, or add gpus to the cluster.")):
        RayExecutor(tmp_path / "logs").run(graph, on_done=lambda r: done.append(r.name))
    graph = JobGraph()
    graph.add("wide", json.loads, {"s": "1"}, resources=Resources(cpus=3))
    with pytest.raises(ValueError, match="job wide needs 3 cpus, and the Ray cluster has 2"):
        RayExecutor(tmp_path / "logs").run(graph)
    assert done == [] and not (tmp_path / "logs").exists()  # Ray would have waited for them forever


def test_an_experiment_whose_job_fails_for_good_names_it_and_what_it_held_back(ray_session, tmp_path, capsys):
    run = tmp_path / "exp"
    args = [*GRID[:3], "methods=[vep]", *GRID[4:], "executor=ray", "ray.retries=0", f"run_dir={run}"]
    config = ExperimentConfig.load(None, args)
    (run / "data").mkdir(parents=True)  # data that someone damaged: collection is done, its metadata is not a dataset's
    (run / "data" / "metadata.json").write_text("{}")
    (run / "experiment.json").write_text(json.dumps({"config": config.to_dict()}))
    assert main(["experiment", *args]) == 1
    err = capsys.readouterr().err
    log = run / "logs" / "values.log"
    assert (f"error: 1 job(s) of {run} failed for good: values (ValueError: {run / 'data' / 'metadata.json'} lacks the "
            f"field(s) ['frame_shape', 'num_episodes', 'num_frames', 'tasks']; it is not a vep-torchrl dataset; log {log}); "
            "not run, as they depend on them: pretrain/vep, train/vep/Phoenix/seed_0, report.") in err
    assert "Traceback" in log.read_text() and not (run / "pretrain").exists()


def test_a_cluster_needs_an_absolute_run_dir(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["experiment", "executor=ray", "ray.address=auto", "run_dir=runs/x"]) == 2
    assert "run_dir runs/x is relative, and the jobs of a Ray cluster (ray.address) run on other nodes" in capsys.readouterr().err
    assert not (tmp_path / "runs" / "x").exists()
