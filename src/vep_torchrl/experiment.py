"""``vep experiment``: the paper's transfer experiment as one resumable pipeline.

One YAML names the benchmark (``atari`` shooters or ``nav``, city navigation), the source
(train) games or cities, the target (test) ones, the methods, the seeds and the budgets.
The runner then

0. with ``behaviour`` (Atari), trains a PPO agent per game whose data an agent plays
   (``vep train``, into ``RUN/behaviour/<game>``): policies in ``collect`` (and
   ``diagnostics``) naming ``run: behaviour`` play with that game's agent, e.g. a mixture
   of an epsilon-greedy final agent, an earlier snapshot (``checkpoint: FRAMES``) and
   uniform-random play, the suboptimal demonstrations of agents that try the task;
1. collects suboptimal data on the train games (``vep collect``) into ``RUN/data``;
2. adds Monte Carlo values (paper Eq. 3; the authors' per-reward-segment Atari values);
3. pretrains one encoder per pretraining method (``vep``, ``tcn``, ``vip``, ``som``,
   ``vr``, ...) into ``RUN/pretrain/<method>``, or with ``pretrain_per_seed`` one per
   (method, seed) into ``RUN/pretrain/<method>/seed_<s>``;
4. trains PPO for every (method, game, seed) into ``RUN/train/<method>/<game>/seed_<s>``,
   on its method's encoder (with ``pretrain_per_seed``, its seed's);
   ``random`` (frozen random encoder) and ``e2e`` (trained end to end) need no pretraining;
5. with ``diagnostics``, collects held-out data of every game (another seed) into
   ``RUN/eval_data`` and diagnoses each pretrained encoder and the random one there
   (``vep evaluate``: value probe, cross-task alignment, task identifiability, smoothness,
   t-SNE) into ``RUN/diagnostics``;
6. writes the report (``vep report``) into ``RUN/report``.

Every step's output is its completion marker (``metadata.json``, ``summary.json``,
``metrics.json``): a finished step is skipped, an interrupted one resumes from its chunks
or checkpoints, so the runner can be stopped and restarted at any time.

The steps are jobs of a :class:`~vep_torchrl.jobs.JobGraph` (:func:`experiment_graph`),
each a module-level function of the config's dict and paths: ``executor: local`` runs
them one after another in this process, in the order above; ``executor: ray`` runs the
independent ones in parallel on Ray, on this machine or a cluster (``ray`` settings,
docs/running_at_scale.md).
"""

from __future__ import annotations

import copy
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .config import YamlConfig
from .data.schema import package_versions, write_json_atomic
from .jobs import (
    RAY_DEFAULTS,
    JobGraph,
    LocalExecutor,
    RayExecutor,
    Resources,
    check_ray_settings,
    raise_for_failures,
)
from .plugins import check_plugins_unchanged, plugin_records
from .runs import give_back, open_run_dir
from .suite import Suite, get_suite, suite_names

__all__ = ["BASELINE_ENCODERS", "STAGES", "ExperimentConfig", "check_steps", "experiment_graph", "run_experiment"]

#: methods that need no pretraining: ``vep train``'s own encoder options
BASELINE_ENCODERS = ("random", "e2e")
#: the experiment's stages, the kinds of its jobs (``ray.resources`` sets each one's needs)
STAGES = ("behaviour", "collect", "values", "pretrain", "heldout", "diagnostics", "train", "report")

@dataclass
class ExperimentConfig(YamlConfig):
    """A transfer experiment (defaults: the built-in smoke-scale demo).

    ``benchmark`` is ``atari`` (games of the shooter suite), ``nav`` (cities, trained as
    ``nav:<City>``) or ``ant`` (mazes, ``ant:<maze>``). ``collect`` reaches :func:`~vep_torchrl.collect.collect_atari` or
    :func:`~vep_torchrl.collect.collect_street_nav`, ``values``
    :meth:`OfflineDataset.add_values`, ``pretrain`` :class:`PretrainConfig` (for every
    pretraining method) and ``train`` :class:`TrainConfig` (for every PPO run). With
    ``rl_on_train_games`` PPO also runs on the source games (in-distribution).

    Args:
        plugins, run_dir, benchmark, scale, train_games, test_games, methods, seeds,
        pretrain_per_seed, rl_on_train_games, collect, values, pretrain, train,
        diagnostics, behaviour, executor, ray: the fields below, each documented where it
        is declared (``vep experiment --help`` lists them with their defaults).

    ``validate`` (run by ``load`` and ``from_dict``) checks the benchmark, the task names,
    the methods and the sections the runner fills in; :func:`check_steps` builds every
    step's own config before the first step runs, and :func:`run_experiment` runs them.

    Examples:
        >>> from vep_torchrl import ExperimentConfig
        >>> config = ExperimentConfig.load(None, ["methods=[vep, tcn, random]", "seeds=[0, 1]",
        ...                                       "run_dir=runs/shooters", "train.ppo.total_frames=4096"])
        >>> config.benchmark, config.train_games, config.rl_games
        ('atari', ['DemonAttack', 'SpaceInvaders'], ['Phoenix'])
        >>> config.pretrain_methods, config.pretrain_runs()
        (['vep', 'tcn'], [('vep', None), ('tcn', None)])
        >>> config.train["ppo"], config.train_dir("vep", "Phoenix", 1).as_posix()
        ({'total_frames': 4096}, 'runs/shooters/train/vep/Phoenix/seed_1')

        City navigation, one pretraining per (method, seed):

        >>> nav = ExperimentConfig.from_dict({"benchmark": "nav", "train_games": ["WallStreet"],
        ...                                   "test_games": ["UnionSquare"], "methods": ["vep", "e2e"],
        ...                                   "seeds": [0, 1], "pretrain_per_seed": True})
        >>> nav.rl_games, nav.pretrain_runs()
        (['UnionSquare'], [('vep', 0), ('vep', 1)])
        >>> ExperimentConfig.from_dict({"methods": ["vepp"]})
        Traceback (most recent call last):
        ...
        ValueError: unknown method(s) ['vepp']; known: ...
        >>> ExperimentConfig.from_dict({"pretrain": {"seed": 3}})
        Traceback (most recent call last):
        ...
        ValueError: pretrain.seed is set by the runner; remove it.
    """

    #: modules (or .py files) imported first, here and in every job, which register methods, encoders, suites (docs/extending.md)
    plugins: list[str] = field(default_factory=list)
    #: the experiment folder: new, empty or this experiment's (it always continues)
    run_dir: str = "runs/experiment"
    #: a suite with a collector: atari, nav, ant or a registered one
    benchmark: str = "atari"
    #: smoke or paper, printed on the report
    scale: str = "smoke"  # "smoke" or "paper": printed on the report
    #: the source tasks: collected, pretrained on
    train_games: list[str] = field(default_factory=lambda: ["DemonAttack", "SpaceInvaders"])
    #: the target tasks PPO transfers to
    test_games: list[str] = field(default_factory=lambda: ["Phoenix"])
    #: pretraining methods (vep pretrain --list) and random / e2e
    methods: list[str] = field(default_factory=lambda: ["vep", "tcn", "random"])
    #: PPO seeds per (method, task)
    seeds: list[int] = field(default_factory=lambda: [0])
    #: one pretraining per (method, seed), RUN/pretrain/<method>/seed_<s>, for PPO's seed s (the seeds' spread then covers pretraining); false: one per method for every seed
    pretrain_per_seed: bool = False
    #: also train PPO on the source tasks (in-distribution)
    rl_on_train_games: bool = False
    #: the suite's collector settings over its defaults (frames_per_task, policy, ...)
    collect: dict[str, Any] = field(default_factory=dict)  # over the benchmark's collect_defaults
    #: Monte Carlo value settings (OfflineDataset.add_values: gamma, reset_on_reward, ...)
    values: dict[str, Any] = field(default_factory=lambda: {"gamma": 0.95, "reset_on_reward": True})
    #: PretrainConfig settings for every method (dataset, method, run_dir and seed are set); by default the smoke budget of 300 steps over PretrainConfig's defaults
    pretrain: dict[str, Any] = field(default_factory=lambda: {"steps": 300, "checkpoint_every": 100})
    #: TrainConfig settings for every PPO run (env, encoder, run_dir and seed are set)
    train: dict[str, Any] = field(default_factory=lambda: {"ppo": {"total_frames": 16_384}, "eval_episodes": 4, "eval_every": 8192})
    #: held-out encoder diagnostics: frames_per_game, frames_per_task, policy; {} turns them off
    diagnostics: dict[str, Any] = field(default_factory=lambda: {"frames_per_game": 3000, "frames_per_task": 600})
    #: TrainConfig settings of one PPO agent per game that `run: behaviour` policies play ({}: none)
    behaviour: dict[str, Any] = field(default_factory=dict)
    #: where the jobs run: local (one after another, in this process) or ray (in parallel)
    executor: str = "local"
    #: the ray executor: address (null: embedded Ray; auto, ray://...: a cluster), num_cpus, max_parallel, retries, resources per stage
    ray: dict[str, Any] = field(default_factory=lambda: copy.deepcopy(RAY_DEFAULTS))

    def validate(self) -> None:
        from .pretrain import METHODS

        for name in ("train_games", "test_games", "methods", "seeds"):
            if not isinstance(getattr(self, name), list) or not getattr(self, name):
                raise ValueError(f"{name} must be a non-empty list, got {getattr(self, name)!r}.")
        collecting = [n for n in suite_names() if get_suite(n).collect is not None]
        if self.benchmark not in collecting:
            raise ValueError(f"benchmark must be a suite with a collector, one of {collecting}, got {self.benchmark!r}.")
        for game in (*self.train_games, *self.test_games):
            self.task_name(game)
        known = sorted(METHODS) + list(BASELINE_ENCODERS)
        unknown = [m for m in self.methods if m not in known]
        if unknown:
            raise ValueError(f"unknown method(s) {unknown}; known: {known} (add one with register_method in a module and load "
                             "it with plugins: [MODULE] or --plugin MODULE; docs/extending.md).")
        if self.scale not in ("smoke", "paper"):
            raise ValueError(f"scale must be 'smoke' or 'paper', got {self.scale!r}.")
        for name in ("run_dir", "dataset", "method", "seed"):
            if name in self.pretrain:
                raise ValueError(f"pretrain.{name} is set by the runner; remove it.")
        for name in ("run_dir", "env", "encoder", "seed"):
            if name in self.train:
                raise ValueError(f"train.{name} is set by the runner; remove it.")
        for name in ("run_dir", "env", "seed"):
            if name in self.behaviour:
                raise ValueError(f"behaviour.{name} is set by the runner; remove it.")
        uses = _uses_behaviour(self.collect_settings.get("policy")) or _uses_behaviour(self.diagnostics_policy)
        if uses and not self.behaviour:
            raise ValueError("a policy plays with `run: behaviour` but no behaviour agents are trained: add a behaviour "
                             "section (e.g. behaviour: {ppo: {total_frames: 250000}, checkpoint_every: 125000}).")
        if self.behaviour and self.benchmark != "atari":
            raise ValueError(f"behaviour agents are trained for Atari; the {self.benchmark} benchmark has demonstrators "
                             "of its own (collect.policy).")
        if self.executor not in ("local", "ray"):
            raise ValueError(f"executor must be 'local' or 'ray', got {self.executor!r}.")
        check_ray_settings(self.ray, STAGES)

    def resources(self, stage: str) -> Resources:
        """What each job of ``stage`` asks Ray for (``ray.resources.<stage>``; one CPU by default)."""
        return Resources.from_dict(self.ray.get("resources", {}).get(stage, {}), f"ray.resources.{stage}")

    @property
    def diagnostics_policy(self) -> Any:
        """The behaviour policy of the held-out diagnostics data."""
        return self.diagnostics.get("policy", self.collect_settings.get("policy"))

    def behaviour_games(self) -> list[str]:
        """The games that need a behaviour agent: the train games if collection uses one,
        every diagnosed game if the diagnostics do."""
        games = []
        if _uses_behaviour(self.collect_settings.get("policy")):
            games += self.train_games
        if self.diagnostics and _uses_behaviour(self.diagnostics_policy):
            games += [*self.train_games, *self.test_games]
        return list(dict.fromkeys(self.task_name(g) for g in games))

    @property
    def pretrain_methods(self) -> list[str]:
        return [m for m in self.methods if m not in BASELINE_ENCODERS]

    def pretrain_runs(self) -> list[tuple[str, int | None]]:
        """``(method, seed)`` of every pretraining: one per method (seed ``None``: PretrainConfig's
        default, the encoder every PPO seed shares), or with ``pretrain_per_seed`` one per
        (method, seed), so that repeating a seed repeats the pretraining as well."""
        seeds = self.seeds if self.pretrain_per_seed else [None]
        return [(method, seed) for method in self.pretrain_methods for seed in seeds]

    def pretrain_seed(self, seed: int) -> int | None:
        """The pretraining (of :meth:`pretrain_runs`) whose encoder the PPO runs of ``seed`` use."""
        return seed if self.pretrain_per_seed else None

    @property
    def suite(self) -> Suite:
        return get_suite(self.benchmark)

    def task_name(self, name: str) -> str:
        """The canonical name of a task of the benchmark; raises for unknown ones."""
        return self.suite.task_name(name)

    @property
    def collect_settings(self) -> dict[str, Any]:
        """``collect`` over the suite's collect defaults (``frames_per_game``,
        ``frames_per_city`` and ``frames_per_maze`` are read as ``frames_per_task``)."""
        return _merged(dict(self.suite.collect_defaults), _renamed_budget(self.collect))

    @property
    def rl_games(self) -> list[str]:
        games = [self.task_name(g) for g in self.test_games]
        if self.rl_on_train_games:
            games = [self.task_name(g) for g in self.train_games] + games
        return games

    def train_dir(self, method: str, game: str, seed: int) -> Path:
        return Path(self.run_dir) / "train" / method / game / f"seed_{seed}"


def _pretrain_name(method: str, seed: int | None) -> str:
    """``vep``, or ``vep/seed_1`` for a per-seed pretraining: one name for its folder
    (``RUN/pretrain/<name>``), its job (``pretrain/<name>``) and its encoder in the
    diagnostics and the report, so that each is found from the others."""
    return method if seed is None else f"{method}/seed_{seed}"


#: the collectors' budget names before they shared ``frames_per_task``
_OLD_BUDGETS = ("frames_per_game", "frames_per_city", "frames_per_maze")


def _renamed_budget(collect: dict[str, Any]) -> dict[str, Any]:
    old = [k for k in _OLD_BUDGETS if k in collect]
    if not old:
        return collect
    if len(old) > 1 or "frames_per_task" in collect:
        raise ValueError(f"collect sets the frame budget twice ({old + [k for k in ('frames_per_task',) if k in collect]}); "
                         "keep frames_per_task.")
    out = {k: v for k, v in collect.items() if k != old[0]}
    out["frames_per_task"] = collect[old[0]]
    return out


def _uses_behaviour(policy: Any) -> bool:
    if isinstance(policy, dict):
        return policy.get("run") == "behaviour" or any(_uses_behaviour(c) for c in policy.get("components", []))
    return False


def _with_behaviour(policy: Any, root: Path) -> Any:
    """``policy`` with ``run: behaviour`` pointing at each game's agent, ``RUN/behaviour/{task}``."""
    if not isinstance(policy, dict):
        return policy
    out = {**policy, "components": [_with_behaviour(c, root) for c in policy["components"]]} if "components" in policy else dict(policy)
    if out.get("run") == "behaviour":
        out["run"] = str(root / "behaviour" / "{task}")
    return out


def _behaviour_config(config: ExperimentConfig, root: Path, game: str):
    from .rl.train import TrainConfig

    spec = {**config.behaviour, "env": f"atari:{game}", "run_dir": str(root / "behaviour" / game), "seed": 0,
            "plugins": config.plugins}
    return _step_config(TrainConfig, spec, f"behaviour (agent for {game})")


def _pretrain_config(config: ExperimentConfig, root: Path, method: str, seed: int | None = None):
    from .pretrain import PretrainConfig

    name = _pretrain_name(method, seed)
    spec = {**config.pretrain, "dataset": str(root / "data"), "method": method, "run_dir": str(root / "pretrain" / name),
            "plugins": config.plugins}
    if seed is not None:  # otherwise PretrainConfig's default, as before per-seed pretraining existed
        spec["seed"] = seed
    return _step_config(PretrainConfig, spec, f"pretrain ({method})" if seed is None else f"pretrain ({method}, seed {seed})")


def _train_config(config: ExperimentConfig, root: Path, architecture: dict[str, Any], method: str, game: str, seed: int):
    from .rl.train import TrainConfig

    # random is seeded by TrainConfig.seed itself: each PPO seed builds its own random encoder
    pretrained = root / "pretrain" / _pretrain_name(method, config.pretrain_seed(seed)) / "encoder"
    encoder = method if method in BASELINE_ENCODERS else str(pretrained)
    spec = {"encoder_arch": architecture, **config.train, "env": f"{config.benchmark}:{game}", "encoder": encoder,
            "seed": seed, "run_dir": str(config.train_dir(method, game, seed)), "plugins": config.plugins}
    return _step_config(TrainConfig, spec, f"train ({method} on {game}, seed {seed})")


def _step_config(cls, spec: dict[str, Any], step: str):
    """``cls`` from its defaults and ``spec``, an error naming the experiment's step."""
    try:
        return cls.from_dict(_merged(cls().to_dict(), spec))
    except (ValueError, TypeError, KeyError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        raise ValueError(f"{step}: {message}") from None


def _architecture(config: ExperimentConfig) -> tuple[dict[str, Any], int]:
    """The pretrained methods' encoder settings and frame stack (random and e2e build the
    same architecture: the comparison is of weights)."""
    from .pretrain import PretrainConfig

    pretrain = _merged(dataclasses.asdict(PretrainConfig()), config.pretrain)
    return pretrain["encoder"], int(pretrain["frame_stack"])


_DIAGNOSTICS_KEYS = ("frames_per_game", "frames_per_task", "policy")


def check_steps(config: ExperimentConfig, root: Path) -> None:
    """Build every step's settings before the first one runs, so that a bad key or value
    fails at once (naming the step), not after hours of collection.

    Where the jobs run on this machine (``executor: local``, or Ray embedded here), each
    section's ``device`` and ``amp`` are resolved here too (:func:`_check_devices`); the
    nodes of a Ray cluster (``ray.address``) are not this machine, so there a job's device
    is resolved by the job itself."""
    import inspect

    from .data import OfflineDataset

    config.suite.check_collect(config.collect_settings, "collect")
    params = inspect.signature(OfflineDataset.add_values).parameters
    unknown = sorted(set(config.values) - (set(params) - {"self"}))
    if unknown:
        raise ValueError(f"values: unknown setting(s) {unknown}; add_values takes {sorted(set(params) - {'self'})}.")
    unknown = sorted(set(config.diagnostics) - set(_DIAGNOSTICS_KEYS))
    if unknown:
        raise ValueError(f"diagnostics: unknown setting(s) {unknown}; it takes {list(_DIAGNOSTICS_KEYS)}.")
    steps = [("behaviour", _behaviour_config(config, root, game)) for game in config.behaviour_games()]
    steps += [("pretrain", _pretrain_config(config, root, method, seed)) for method, seed in config.pretrain_runs()]
    architecture, _ = _architecture(config)
    steps += [("train", _train_config(config, root, architecture, method, game, seed))
              for method in config.methods for game in config.rl_games for seed in config.seeds]
    if config.executor == "local" or {**RAY_DEFAULTS, **config.ray}["address"] is None:
        _check_devices(steps)


def _check_devices(steps: list[tuple[str, Any]]) -> None:
    """Resolve each step's ``device`` and ``amp`` on this machine: ``ValueError`` naming the
    experiment's key (``pretrain.device``, ``train.amp``, ...) for a device it lacks or a
    precision the device cannot run, the errors of :mod:`vep_torchrl.devices`."""
    from .devices import resolve_amp, resolve_device

    for section, step in steps:
        device = resolve_device(step.device, f"{section}.device")
        resolve_amp(step.amp, device, f"{section}.amp")


def _merged(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in update.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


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
    import json

    if not (root / "experiment.json").exists():
        return
    before, now = json.loads((root / "experiment.json").read_text())["config"], config.to_dict()
    before.setdefault("benchmark", "atari")  # runs from before navigation existed
    before.setdefault("behaviour", {})  # and from before behaviour agents
    before.setdefault("pretrain_per_seed", False)  # and from before per-seed pretraining
    changed = [k for k, begun in _started(root).items() if begun and before.get(k) != now[k]]
    if changed:
        detail = "; ".join(f"{k} was {before.get(k)!r}, now {now[k]!r}" for k in changed)
        raise ValueError(f"{root} was run with other settings ({detail}), and those steps have begun: use a new "
                         "run_dir, or restore them.")


def _status(done: bool, started: bool) -> str:
    return "done, skipped" if done else ("resuming" if started else "running")



def run_experiment(config: ExperimentConfig) -> dict[str, Any]:
    """Run (or finish) every step; returns the report (also in ``RUN/report``).

    Every step's settings are checked first; ``run_dir`` is locked while it runs and must
    be new, empty or an experiment's. With ``executor: ray`` a job that fails for good is
    reported with its log while the jobs that do not depend on it go on; then
    :class:`~vep_torchrl.jobs.JobsFailedError` names every failed and skipped job."""
    root = Path(config.run_dir)
    with open_run_dir(root, "experiment", resume=(root / "experiment.json").exists()) as lock:
        try:
            check_steps(config, root)
            _check_unchanged(root, config)
            if (root / "experiment.json").exists():  # a begun experiment goes on with the plugins it began with
                check_plugins_unchanged(json.loads((root / "experiment.json").read_text()).get("plugins"), config.plugins,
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
    return RayExecutor(root / "logs", **settings)


def experiment_graph(config: ExperimentConfig) -> JobGraph:
    """The experiment's jobs, in the order the local executor runs them: the behaviour
    agents, collection, values, pretraining per method (per (method, seed) with
    ``pretrain_per_seed``), the held-out data, the diagnostics, PPO per (method, game,
    seed), the report. Each depends only on what it reads: PPO on the pretraining of its
    encoder (``random`` and ``e2e`` on nothing), the held-out data on the agents that play
    it, the diagnostics on every pretraining, the report on every PPO run and the
    diagnostics."""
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


# -- the jobs: module-level functions of plain data, so that they run in any process ------------


def _behaviour_job(config: dict[str, Any], game: str) -> None:
    from .rl.train import run_training

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    run = root / "behaviour" / game
    done, started = (run / "metrics.json").exists(), (run / "config.json").exists()
    print(f"[behaviour] agent for {game} -> {run}: {_status(done, started)}")
    if not done:
        run_training(_behaviour_config(config, root, game), resume=started)


def _collect_job(config: dict[str, Any]) -> None:
    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    data = root / "data"
    done, started = (data / "metadata.json").exists(), (data / "chunks").exists()
    print(f"[collect] {', '.join(config.train_games)} -> {data}: {_status(done, started)}")
    if not done:
        settings = config.collect_settings
        settings["policy"] = _with_behaviour(settings.get("policy"), root)
        frames = settings.pop("frames_per_task")
        config.suite.collect(str(data), config.train_games, frames, resume=started, **settings)


def _values_job(config: dict[str, Any], begun: bool) -> None:
    """Check the collected data, and add the values where a method or the diagnostics need
    them; values that ``begun`` steps read and someone has since recomputed otherwise are
    refused."""
    from .data import OfflineDataset
    from .pretrain import get_method

    config = ExperimentConfig.from_dict(config)
    data = Path(config.run_dir) / "data"
    dataset = OfflineDataset.load(data).check(values=False)  # the values are checked below, and by pretraining
    wanted = {"binarize": True, "normalize": False, **config.values}
    # values only where a method samples by them (the diagnostics probe them too)
    needed = bool(config.diagnostics) or any(get_method(m).needs_values for m in config.pretrain_methods)
    # the settings values/config.json records (allow_open_end is not one: it allows, it does not change values)
    changed = dataset.has_values and {k: dataset.value_config[k] for k, v in wanted.items()
                                      if k in dataset.value_config and dataset.value_config[k] != v}
    if needed and changed and begun:  # values a begun step used, changed by someone else
        raise ValueError(f"{data / 'values'} holds values computed with {changed}, not the experiment's {wanted}, and steps "
                         f"that read them have begun: restore them (`vep values {data}` with the experiment's settings), or "
                         "use a new run_dir (nothing was changed).")
    if needed and (not dataset.has_values or changed):
        print(f"[values] {wanted}")
        dataset.add_values(**config.values)


def _pretrain_job(config: dict[str, Any], method: str, seed: int | None = None) -> None:
    import json

    from .data import OfflineDataset
    from .data.dataset import check_fingerprint
    from .pretrain import Pretrainer

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    run = root / "pretrain" / _pretrain_name(method, seed)
    done, started = (run / "summary.json").exists(), (run / "config.json").exists()
    print(f"[pretrain] {method}{'' if seed is None else f', seed {seed}'} -> {run}: {_status(done, started)}")
    if done:  # reused only on the frames and values it was trained on
        check_fingerprint(json.loads((run / "summary.json").read_text()).get("dataset_fingerprint"),
                          OfflineDataset.load(root / "data").fingerprint,
                          f"{run} is finished", "restore the values it trained on, or use a new run_dir")
    else:
        Pretrainer(_pretrain_config(config, root, method, seed), resume=started).run()


def _heldout_job(config: dict[str, Any]) -> None:
    """Collect held-out data of every game (another seed than the pretraining data's) and
    add its values; not needed once the diagnostics it feeds are done."""
    from .data import OfflineDataset

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    data = root / "eval_data"
    if not _undiagnosed(config, root):
        print(f"[heldout] -> {data}: not needed, the diagnostics are finished")
        return
    done, started = (data / "metadata.json").exists(), (data / "chunks").exists()
    games = list(dict.fromkeys(config.task_name(g) for g in (*config.train_games, *config.test_games)))
    print(f"[heldout] {', '.join(games)} -> {data}: {_status(done, started)}")
    if not done:
        collect = {k: v for k, v in config.collect_settings.items() if k in config.suite.held_out_keys}
        if "policy" in collect or "policy" in config.diagnostics:
            collect["policy"] = _with_behaviour(config.diagnostics_policy, root)
        seed = int(config.collect.get("seed", 0)) + 1  # held out: other episodes than the pretraining data's
        config.suite.collect(str(data), games, config.diagnostics.get("frames_per_game", 3000), seed=seed,
                             resume=started, **collect)
    dataset = OfflineDataset.load(data)
    if not dataset.has_values:
        dataset.add_values(**config.values)


def _diagnosed_names(config: ExperimentConfig) -> list[str]:
    """The encoders the diagnostics hold: each pretraining's and the random one's."""
    return [_pretrain_name(m, s) for m, s in config.pretrain_runs()] + (["random"] if "random" in config.methods else [])


def _undiagnosed(config: ExperimentConfig, root: Path) -> list[str]:
    """The encoders that ``RUN/diagnostics`` lacks: all of them before it is written, then
    those of the methods and seeds added to the run since."""
    import json

    file = root / "diagnostics" / "diagnostics.json"
    before = set(json.loads(file.read_text())["encoders"]) if file.exists() else set()
    return [name for name in _diagnosed_names(config) if name not in before]


def _diagnostics_job(config: dict[str, Any]) -> None:
    """Diagnose each pretrained encoder (each seed's, with ``pretrain_per_seed``: named
    ``vep/seed_1``, ...) and the frozen random one on the held-out data; again, every
    encoder on the same frames, where methods or seeds were added since."""
    import torch

    from .data import OfflineDataset
    from .diagnostics import evaluate_encoders
    from .models import build_encoder, load_encoder

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    out, data = root / "diagnostics", root / "eval_data"
    missing, written = _undiagnosed(config, root), (out / "diagnostics.json").exists()
    status = f"again, for the encoder(s) added since: {', '.join(missing)}" if written and missing else _status(not missing, out.exists())
    print(f"[diagnostics] encoders on {data} -> {out}: {status}")
    if not missing:
        return
    architecture, frame_stack = _architecture(config)
    dataset = OfflineDataset.load(data)
    encoders = {name: load_encoder(root / "pretrain" / name / "encoder") for name in _diagnosed_names(config) if name != "random"}
    if "random" in config.methods:
        torch.manual_seed(0)  # the encoder of the seed-0 PPO runs
        c, h, w = dataset.frame_shape
        encoders["random"] = build_encoder(architecture, (c * frame_stack, h, w), source=str(data))
    fit = [dataset.task_names.index(config.task_name(g)) for g in config.train_games]
    evaluate_encoders(encoders, dataset, fit, out, frames_per_task=config.diagnostics.get("frames_per_task", 600))


def _train_job(config: dict[str, Any], method: str, game: str, seed: int) -> None:
    from .rl.train import run_training

    config = ExperimentConfig.from_dict(config)
    root = Path(config.run_dir)
    run = config.train_dir(method, game, seed)
    done, started = (run / "metrics.json").exists(), (run / "config.json").exists()
    print(f"[train] {method} on {game}, seed {seed} -> {run}: {_status(done, started)}")
    if not done:
        architecture, _ = _architecture(config)
        run_training(_train_config(config, root, architecture, method, game, seed), resume=started)


def _report_job(config: dict[str, Any]) -> dict[str, Any]:
    from .report import make_report

    return make_report(ExperimentConfig.from_dict(config).run_dir)
