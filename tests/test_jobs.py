"""The job graph and its executors: ordering and dependencies on plain jobs (exact), and
the experiment's graph run by the local executor."""

import json

import pytest

from vep_torchrl.experiment import ExperimentConfig, experiment_graph
from vep_torchrl.jobs import JobGraph, LocalExecutor, Resources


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


def test_the_local_executor_runs_in_graph_order_and_stops_at_a_failure():
    log = []
    results = LocalExecutor().run(_diamond(log))
    assert log == ["a", "b", "c", "d", "e"]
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
