"""The experiment's job graph (:func:`experiment_graph`) and its run
(:func:`run_experiment`): the executor it runs on, and the checks of a run that has begun."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ..data.schema import package_versions, write_json_atomic
from ..files import read_json
from ..jobs import RAY_DEFAULTS, JobGraph, LocalExecutor, RayExecutor, check_reachable, raise_for_failures
from ..plugins import check_plugins_unchanged, plugin_records
from ..runs import give_back, open_run_dir
from .config import ExperimentConfig, _pretrain_name, _uses_behaviour, check_steps
from .jobs import (
    _behaviour_job,
    _collect_job,
    _diagnostics_job,
    _heldout_job,
    _pretrain_job,
    _report_job,
    _train_job,
    _values_job,
)

__all__ = ["experiment_graph", "run_experiment"]


def _started(root: Path) -> dict[str, bool]:
    """Which of the settings' steps have begun in ``root`` (their outputs exist)."""
    pretrained = any(root.glob("pretrain/*/config.json")) or any(root.glob("pretrain/*/seed_*/config.json"))
    diagnosed = (root / "eval_data").exists() or (root / "diagnostics").exists()
    collected = (root / "data").exists()
    return {
        "benchmark": collected or any(root.glob("behaviour/*/config.json")),
        "train_games": collected,
        "behaviour": any(root.glob("behaviour/*/config.json")),
        "collect": collected,
        "values": pretrained or diagnosed,
        "pretrain": pretrained,
        # part of pretraining's settings: it decides which encoder each PPO seed reads
        "pretrain_per_seed": pretrained,
        "train": any(root.glob("train/*/*/seed_*/config.json")),
        "diagnostics": diagnosed,
    }


def _check_unchanged(root: Path, config: ExperimentConfig) -> None:
    """Refuse to continue a run with other settings for a step that has begun (methods,
    test games, seeds and ``rl_on_train_games`` may grow: their new steps just run; a
    section whose steps have not begun may change)."""
    if not (root / "experiment.json").exists():
        return
    before, now = read_json(root / "experiment.json", what="experiment record")["config"], config.to_dict()
    before.setdefault("benchmark", "atari")  # runs from before navigation existed
    before.setdefault("behaviour", {})  # and from before behaviour agents
    before.setdefault("pretrain_per_seed", False)  # and from before per-seed pretraining
    changed = [k for k, begun in _started(root).items() if begun and before.get(k) != now[k]]
    if changed:
        detail = "; ".join(f"{k} was {before.get(k)!r}, now {now[k]!r}" for k in changed)
        raise ValueError(f"{root} was run with other settings ({detail}), and those steps have begun: use a new "
                         "run_dir, or restore them.")


def run_experiment(config: ExperimentConfig) -> dict[str, Any]:
    """Run (or finish) every step; returns the report (also in ``RUN/report``).

    Every step's settings are checked first; ``run_dir`` is locked while it runs and must
    be new, empty or an experiment's. With ``executor: ray`` a job that fails for good is
    reported with its log while the jobs that do not depend on it go on; then
    :class:`~vep_torchrl.jobs.JobsFailedError` names every failed and skipped job.

    Args:
        config: the experiment; its ``executor`` picks the executor that runs
            :func:`experiment_graph`'s jobs.

    Returns:
        The report of the ``report`` job (what ``RUN/report/report.json`` holds).

    Examples:
        A bad step's setting is refused before anything is written (a real run collects,
        pretrains and trains PPO: minutes, even at the smallest budgets):

        >>> import os, tempfile
        >>> from vep_torchrl.experiment import ExperimentConfig, run_experiment
        >>> run_dir = os.path.join(tempfile.mkdtemp(), "exp")
        >>> config = ExperimentConfig.load(None, [f"run_dir={run_dir}", "train.ppo.total_frame=4096"])
        >>> run_experiment(config)
        Traceback (most recent call last):
        ...
        ValueError: train (vep on Phoenix, seed 0): unknown ppo setting(s) ['total_frame']; known: [...].
        >>> os.path.exists(run_dir)
        False
    """
    root = Path(config.run_dir)
    with open_run_dir(root, "experiment", resume=(root / "experiment.json").exists()) as lock:
        try:
            check_steps(config, root)
            _check_unchanged(root, config)
            if (root / "experiment.json").exists():  # a begun experiment goes on with the plugins it began with
                check_plugins_unchanged(read_json(root / "experiment.json", what="experiment record").get("plugins"), config.plugins,
                                        f"the experiment {root}")
            executor = _executor(config, root)
        except Exception:
            give_back(lock)  # refused before anything was written: no folder or lock is left
            raise
        write_json_atomic(root / "experiment.json", {"config": config.to_dict(), "versions": package_versions(),
                                                     "plugins": plugin_records(config.plugins)})
        results = executor.run(experiment_graph(config))
        raise_for_failures(results, str(root), "the experiment")
        return results["report"].value


def _executor(config: ExperimentConfig, root: Path) -> LocalExecutor | RayExecutor:
    if config.executor == "local":
        return LocalExecutor()
    settings = {k: v for k, v in {**RAY_DEFAULTS, **config.ray}.items() if k != "resources"}
    if settings["address"] is not None and not root.is_absolute():
        raise ValueError(f"run_dir {root} is relative, and the jobs of a Ray cluster (ray.address) run on other nodes, in "
                         "other folders: give run_dir as an absolute path on storage every node sees.")
    executor = RayExecutor(root / "logs", **settings)
    check_reachable(settings["address"])  # within seconds, before experiment.json: Ray retries for minutes
    return executor


def experiment_graph(config: ExperimentConfig) -> JobGraph:
    """The experiment's jobs, in the order the local executor runs them: the behaviour
    agents, collection, values, pretraining per method (per (method, seed) with
    ``pretrain_per_seed``), the held-out data, the diagnostics, PPO per (method, game,
    seed), the report. Each depends only on what it reads: PPO on the pretraining of its
    encoder (``random`` and ``e2e`` on nothing), the held-out data on the agents that play
    it, the diagnostics on every pretraining, the report on every PPO run and the
    diagnostics.

    Args:
        config: the experiment.

    Returns:
        The :class:`~vep_torchrl.jobs.JobGraph`; each job's kwargs are plain data (the
        config's dict and its own method, game and seed), and its resources are the
        config's for its stage (:meth:`ExperimentConfig.resources`).

    Examples:
        >>> import tempfile
        >>> from vep_torchrl.experiment import ExperimentConfig, experiment_graph
        >>> config = ExperimentConfig.load(None, [f"run_dir={tempfile.mkdtemp()}", "methods=[vep, random]",
        ...                                       "diagnostics={}", "ray.resources.train.memory_gb=2"])
        >>> graph = experiment_graph(config)
        >>> graph.names
        ['collect', 'values', 'pretrain/vep', 'train/vep/Phoenix/seed_0', 'train/random/Phoenix/seed_0',
         'report']
        >>> graph["train/vep/Phoenix/seed_0"].deps, graph["train/random/Phoenix/seed_0"].deps
        (('pretrain/vep',), ())
        >>> graph["report"].deps
        ('train/vep/Phoenix/seed_0', 'train/random/Phoenix/seed_0')
        >>> job = graph["train/vep/Phoenix/seed_0"]
        >>> job.kwargs["method"], job.kwargs["seed"], job.resources.memory_gb
        ('vep', 0, 2)
    """
    root = Path(config.run_dir)
    spec = {"config": config.to_dict()}
    graph = JobGraph()

    def add(name: str, stage: str, fn, deps=(), **kwargs) -> str:
        graph.add(name, fn, {**spec, **kwargs}, deps=deps, resources=config.resources(stage))
        return name

    agents = {game: add(f"behaviour/{game}", "behaviour", _behaviour_job, game=game) for game in config.behaviour_games()}
    uses = _uses_behaviour(config.collect_settings.get("policy"))
    collect = add("collect", "collect", _collect_job, [agents[config.task_name(g)] for g in config.train_games] if uses else [])
    # whether steps that read the values have begun, as the runner found the folder (the
    # held-out data, which may now start beside the values, does not count)
    values = add("values", "values", _values_job, [collect], begun=_started(root)["values"])
    pretrained = {(m, s): add(f"pretrain/{_pretrain_name(m, s)}", "pretrain", _pretrain_job, [values], method=m,
                              **({} if s is None else {"seed": s}))
                  for m, s in config.pretrain_runs()}
    ends = []
    if config.diagnostics:
        games = list(dict.fromkeys(config.task_name(g) for g in (*config.train_games, *config.test_games)))
        heldout = add("heldout", "heldout", _heldout_job, [agents[g] for g in games if g in agents] if _uses_behaviour(
            config.diagnostics_policy) else [])
        ends.append(add("diagnostics", "diagnostics", _diagnostics_job, [heldout, *pretrained.values()]))
    for method in config.methods:
        for game in config.rl_games:
            for seed in config.seeds:
                encoder = (method, config.pretrain_seed(seed))
                ends.append(add(f"train/{method}/{game}/seed_{seed}", "train", _train_job,
                                [pretrained[encoder]] if encoder in pretrained else [], method=method, game=game, seed=seed))
    add("report", "report", _report_job, ends)
    return graph
