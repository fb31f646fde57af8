"""The experiment's config: :class:`ExperimentConfig`, its validation, and the settings of
every step it runs, built (and checked, :func:`check_steps`) from it."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..config import YamlConfig
from ..config_checks import MAX_COUNT, MAX_SEED, check_at_most, check_number, usable_cpus
from ..jobs import RAY_DEFAULTS, Resources, check_ray_settings
from ..suite import Suite, get_suite, suite_names

__all__ = ["BASELINE_ENCODERS", "STAGES", "ExperimentConfig", "check_steps"]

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
        from ..pretrain import METHODS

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
        for i, seed in enumerate(self.seeds):
            check_number(f"seeds[{i}]", seed, low=0, high=MAX_SEED, integer=True)
        if self.executor not in ("local", "ray"):
            raise ValueError(f"executor must be 'local' or 'ray', got {self.executor!r}.")
        check_ray_settings(self.ray, STAGES)
        self._check_numbers()

    def _check_numbers(self) -> None:
        """The collection's and the diagnostics' numbers, and the jobs' CPUs on this machine:
        bounded, before a folder is made (a planner's horizon of 10^9 stalled the collection
        after the folder and its lock were made)."""
        collect = self.collect_settings
        for name, low, high in (("frames_per_task", 1, MAX_COUNT), ("num_envs", 1, 4096), ("workers", 1, 256),
                                ("chunk_frames", 1, MAX_COUNT), ("max_episode_frames", 1, MAX_COUNT), ("seed", 0, MAX_SEED)):
            if name in collect and collect[name] is not None:
                check_number(f"collect.{name}", collect[name], low=low, high=high, integer=True)
        if collect.get("sticky_actions") is not None:
            check_number("collect.sticky_actions", collect["sticky_actions"], low=0, high=1)
        for name in ("frames_per_game", "frames_per_task"):
            if name in self.diagnostics:
                check_number(f"diagnostics.{name}", self.diagnostics[name], low=10, high=MAX_COUNT, integer=True)
        if self.executor == "local" or {**RAY_DEFAULTS, **self.ray}["address"] is None:
            cpus = usable_cpus()  # each job's threads are its CPUs (jobs.Resources.threads), on this machine
            for stage in STAGES:
                check_at_most(f"ray.resources.{stage}.cpus", self.resources(stage).cpus, cpus,
                              f"a job's threads are its CPUs, and this process may use {cpus}")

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


def _behaviour_config(config: ExperimentConfig, root: Path, game: str):
    from ..rl.train import TrainConfig

    spec = {**config.behaviour, "env": f"atari:{game}", "run_dir": str(root / "behaviour" / game), "seed": 0,
            "plugins": config.plugins}
    return _step_config(TrainConfig, spec, f"behaviour (agent for {game})")


def _pretrain_config(config: ExperimentConfig, root: Path, method: str, seed: int | None = None):
    from ..pretrain import PretrainConfig

    name = _pretrain_name(method, seed)
    spec = {**config.pretrain, "dataset": str(root / "data"), "method": method, "run_dir": str(root / "pretrain" / name),
            "plugins": config.plugins}
    if seed is not None:  # otherwise PretrainConfig's default, as before per-seed pretraining existed
        spec["seed"] = seed
    return _step_config(PretrainConfig, spec, f"pretrain ({method})" if seed is None else f"pretrain ({method}, seed {seed})")


def _train_config(config: ExperimentConfig, root: Path, architecture: dict[str, Any], method: str, game: str, seed: int):
    from ..rl.train import TrainConfig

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
    from ..pretrain import PretrainConfig

    pretrain = _merged(dataclasses.asdict(PretrainConfig()), config.pretrain)
    return pretrain["encoder"], int(pretrain["frame_stack"])


_DIAGNOSTICS_KEYS = ("frames_per_game", "frames_per_task", "policy")


def check_steps(config: ExperimentConfig, root: Path) -> None:
    """Build every step's settings before the first one runs, so that a bad key or value
    fails at once (naming the step), not after hours of collection.

    Where the jobs run on this machine (``executor: local``, or Ray embedded here), each
    section's ``device`` and ``amp`` are resolved here too (:func:`_check_devices`); the
    nodes of a Ray cluster (``ray.address``) are not this machine, so there a job's device
    is resolved by the job itself.

    Args:
        config: the experiment.
        root: its folder (``run_dir``), where the steps' outputs would go; nothing is written.

    Raises ``ValueError`` naming the step and the setting.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> from vep_torchrl.experiment import ExperimentConfig, check_steps
        >>> root = Path(tempfile.mkdtemp())
        >>> check_steps(ExperimentConfig.load(None, [f"run_dir={root}"]), root)  # every step's settings build
        >>> check_steps(ExperimentConfig.load(None, [f"run_dir={root}", "values={gama: 0.9}"]), root)
        Traceback (most recent call last):
        ...
        ValueError: values: unknown setting(s) ['gama']; add_values takes ['allow_open_end', 'binarize',
        'gamma', 'normalize', 'reset_on_reward'].
        >>> check_steps(ExperimentConfig.load(None, [f"run_dir={root}", "pretrain.stpes=10"]), root)
        Traceback (most recent call last):
        ...
        ValueError: pretrain (vep): unknown config key(s) ['stpes']; known keys: [...]. Did you mean 'steps'
        for 'stpes'?
        >>> list(root.iterdir())
        []
    """
    import inspect

    from ..data import OfflineDataset

    config.suite.check_collect(config.collect_settings, "collect")
    policy = config.collect_settings.get("policy")
    if config.benchmark == "atari" and isinstance(policy, dict) and "run" not in repr(policy):
        import numpy as np

        from ..collect import make_policy

        try:  # a planner's horizon, a mixture's weights: before a folder is made (agents are checked by their jobs)
            make_policy(policy, 1, np.random.default_rng(0), None)
        except ValueError as err:
            raise ValueError(f"collect.policy: {err}") from None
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
    from ..devices import resolve_amp, resolve_device

    for section, step in steps:
        device = resolve_device(step.device, f"{section}.device")
        resolve_amp(step.amp, device, f"{section}.amp")


def _merged(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in update.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out
