"""The ``vep`` command's argument parser: one subcommand per stage; the config-driven ones
take ``key=value`` overrides and flags in any order, and ``--help`` lists their config keys."""

from __future__ import annotations

import argparse
import importlib
import json

from ..config_checks import MAX_COUNT, MAX_SEED, number_arg
from . import commands

__all__ = ["DEBUG_ENV", "UsageError", "build_parser", "parse_args"]

#: the environment variable that, set to 1, makes errors show their traceback
DEBUG_ENV = "VEP_DEBUG"


class UsageError(Exception):
    """A command line argparse refused (the ``vep`` command exits 2 with its one-line message)."""


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` instead of printing the
    usage and exiting, so that :func:`main` reports them on one line."""

    #: ``"module:Class"`` of the config a subcommand reads; ``--help`` lists its keys
    #: (imported only then, so that ``vep --help`` stays fast)
    config_class: str | None = None

    def __init__(self, *args, **kwargs):
        # every flag's --help line ends with its default
        kwargs.setdefault("formatter_class", argparse.ArgumentDefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see `{self.prog} --help`)")

    def format_help(self) -> str:
        text = super().format_help()
        if self.config_class:
            module, _, name = self.config_class.partition(":")
            text += "\n" + getattr(importlib.import_module(module), name).help_text() + "\n"
        return text


def _config_command(sub, name: str, help: str, description: str, config_class: str) -> argparse.ArgumentParser:
    """A subcommand configured by a YAML file (--config) and key=value overrides of
    ``config_class`` (whose keys ``--help`` lists); flags and overrides mix in any order
    (:func:`parse_args`)."""
    p = sub.add_parser(name, help=help, description=f"{description} Settings come from --config and key=value overrides, "
                       "given in any order with the flags.")
    p.config_class = config_class
    p.add_argument("overrides", nargs="*", help="key=value settings (dotted keys reach sections)")
    p.add_argument("--config", help="a YAML file of settings (overrides win)")
    return p


def _version() -> str:
    from .. import __version__  # the package's top level: read when the parser is built

    return __version__


def build_parser() -> argparse.ArgumentParser:
    """The ``vep`` command's argument parser: a subcommand per stage (``inspect``,
    ``values``, ``toy``, ``import``, ``collect``, ``evaluate``, ``pretrain``, ``train``,
    ``experiment``, ``demo``, ``report``), each setting ``func`` to the ``cmd_<name>`` that
    runs it; ``--debug`` and ``--plugin`` go before or after the subcommand.

    Its errors raise :class:`UsageError` instead of printing the usage and exiting. Parse
    with :func:`parse_args`, which also collects ``key=value`` overrides given after a flag.

    Returns:
        A new ``argparse.ArgumentParser``.

    Examples:
        >>> from vep_torchrl.cli import build_parser
        >>> parser = build_parser()
        >>> parser.prog
        'vep'
        >>> args = parser.parse_args(["values", "data/toy", "--gamma", "0.9", "--reset-on-reward"])
        >>> args.command, args.path, args.gamma, args.reset_on_reward, args.func.__name__
        ('values', 'data/toy', 0.9, True, 'cmd_values')
        >>> parser.parse_args(["values"])
        Traceback (most recent call last):
        ...
        vep_torchrl.cli.parser.UsageError: vep values: the following arguments are required: path ...
    """
    parser = _Parser(prog="vep", description="Value Explicit Pretraining for TorchRL.",
                     epilog=f"Errors are one line (exit 2: bad arguments or config; 1: a failure while running); "
                            f"--debug (or {DEBUG_ENV}=1) shows the traceback.")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    parser.add_argument("--version", action="version", version=f"vep-torchrl {_version()}",
                        help="print the installed version and exit")
    parser.add_argument("--plugin", action="append", default=[], dest="plugins_first", metavar="MODULE",
                        help="import a module (or .py file) that registers methods, samplers, losses, encoders or suites "
                             "first (repeatable; docs/extending.md)")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("inspect", help="summarise and validate a dataset (exit 1 on problems)")
    p.add_argument("path")
    p.add_argument("--bins", type=int, default=10, help="value histogram bins")
    p.add_argument("--json", help="also write the summary and problems to this JSON file")
    p.add_argument("--verify", action="store_true", help="also check every file's SHA-256 against its manifest (reads everything)")
    p.set_defaults(func=commands.cmd_inspect)

    p = sub.add_parser("values", help="compute Monte Carlo values (paper Eq. 3) into a dataset")
    p.add_argument("path")
    p.add_argument("--gamma", type=number_arg(low=0, high=1), default=0.95)
    p.add_argument("--reset-on-reward", action="store_true",
                   help="stop each return at the next rewarded frame (the authors' Atari values)")
    p.add_argument("--raw-rewards", action="store_true", help="use raw rewards instead of binarised ones")
    p.add_argument("--normalize", action="store_true", help="scale values into (0, 1] per task")
    p.add_argument("--allow-open-end", action="store_true",
                   help="treat a final episode without done as truncated")
    p.set_defaults(func=commands.cmd_values)

    p = sub.add_parser("toy", help="generate the toy dataset (value visible in the frames)",
                       description="Generate the toy dataset: a marker's random walk up a track to a goal line, its "
                                   "height the value; each task draws the track with its own background, brightness "
                                   "and marker (docs/datasets.md). Writes an OfflineDataset into PATH.")
    p.add_argument("path", help="the dataset folder to write (new or empty)")
    p.add_argument("--tasks", type=int, default=2, help="tasks (each its own look)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per task")
    p.add_argument("--max-steps", type=int, default=100, help="the longest episode, in steps")
    p.add_argument("--seed", type=int, default=0, help="seeds the episodes")
    p.set_defaults(func=commands.cmd_toy)

    p = sub.add_parser("import", help="import a published dataset from a local folder")
    p.add_argument("format", choices=["d4rl-atari", "dqn-replay", "torchrl"])
    p.add_argument("source", help="d4rl-atari root, a replay_logs folder, or a TorchRL memmap folder")
    p.add_argument("path", help="the new dataset folder")
    p.add_argument("--game", help="d4rl-atari: game folder under SOURCE")
    p.add_argument("--runs", type=int, nargs="*", help="d4rl-atari: run numbers (default all)")
    p.add_argument("--epochs", type=int, nargs="*", help="epochs / checkpoint numbers (default all)")
    p.add_argument("--task", help="task name (default: from the folder)")
    p.add_argument("--pixels-key", help="torchrl: the image key (default pixels or observation)")
    p.add_argument("--keep-padding", action="store_true", help="keep Dopamine's black padding frames")
    p.set_defaults(func=commands.cmd_import)

    p = sub.add_parser("collect", help="collect unlabeled data from behaviour policies (Atari shooters, city navigation)")
    p.add_argument("path", help="the new dataset folder")
    p.add_argument("--benchmark", default="atari",
                   help="a benchmark suite with a collector: atari (default), nav, ant, or one registered with register_suite")
    p.add_argument("--games", "--cities", "--mazes", "--tasks", dest="tasks", nargs="+",
                   help="one task each: suite games (default SpaceInvaders DemonAttack), cities (default WallStreet "
                        "UnionSquare) or ant mazes (default empty7x7 medium7x7a)")
    p.add_argument("--frames", type=number_arg(low=1, high=MAX_COUNT, integer=True), default=20_000,
                   help="frames per task (whole episodes)")
    p.add_argument("--policy",
                   help="behaviour policy as YAML. Atari: {kind: random} (default), {kind: sticky, repeat: 0.8}, "
                        "{kind: epsilon_greedy, run: DIR}, {kind: planner, horizon: 12, rollouts: 1, epsilon: 0.0}, {kind: mixture, components: [...], weights: [...]}. "
                        "nav: {kind: route} (default; options waypoints, length: [lo, hi], completion, min_return) "
                        "or {kind: random}. ant: {kind: trot} (default; options detour, noise) or {kind: random}")
    p.add_argument("--env-kwargs",
                   help="nav: StreetNavEnv settings as YAML, e.g. '{start_radius: 5}'; ant: AntMaze settings, e.g. '{style: 3}'")
    p.add_argument("--envs", type=number_arg(low=1, high=4096, integer=True), help="Atari: envs stepped together (default 8)")
    p.add_argument("--workers", type=number_arg(low=1, high=256, integer=True), default=1,
                   help="processes playing (Atari: each with envs / workers envs)")
    p.add_argument("--sticky-actions", type=number_arg(low=0, high=1), help="Atari: ALE's repeat-action probability (default 0)")
    p.add_argument("--chunk-frames", type=number_arg(low=1, high=MAX_COUNT, integer=True), default=20_000,
                   help="frames per atomically committed chunk")
    p.add_argument("--gamma", type=number_arg(low=0, high=1), default=0.95, help="for the Monte Carlo values added at the end")
    p.add_argument("--seed", type=number_arg(low=0, high=MAX_SEED, integer=True), default=0)
    p.add_argument("--resume", action="store_true", help="continue an interrupted collection in PATH")
    p.set_defaults(func=commands.cmd_collect)

    p = sub.add_parser("evaluate", help="diagnose frozen encoders offline: value probe, alignment, task, t-SNE")
    p.add_argument("encoder", help="an encoder checkpoint folder")
    p.add_argument("dataset", help="a dataset with values (held-out data, ideally)")
    p.add_argument("--compare", nargs="*", default=[], help="more encoders, measured and mapped side by side")
    p.add_argument("--fit-tasks", nargs="*", help="tasks the value probe is fit on (default all); the others are unseen")
    p.add_argument("--frames-per-task", type=number_arg(low=10, high=10**7, integer=True), default=2000,
                   help="valued frames embedded per task (at least 10: the probe's fit)")
    p.add_argument("--triplets", type=number_arg(low=0, high=10**7, integer=True), default=2048,
                   help="value-matched triplets of the dataset scored for the triplet accuracy (0: none)")
    p.add_argument("--v-thresh", type=number_arg(low=0, high=1, low_open=True, high_open=True), default=0.1,
                   help="their value window (the VEP sampler's v_thresh)")
    p.add_argument("--out", default="runs/evaluate")
    p.add_argument("--seed", type=number_arg(low=0, high=MAX_SEED, integer=True), default=0)
    p.add_argument("--device", default="auto",
                   help="where the encoders embed: auto (CUDA when present, else cpu), cpu, cuda, cuda:N or mps")
    p.set_defaults(func=commands.cmd_evaluate)

    p = _config_command(
        sub,
        "pretrain",
        "pretrain an encoder (vep, vep_eq1, vep_infonce, vep_temporal, tcn, vip, som, vr; --list)",
        "Pretrain an encoder, e.g. `vep pretrain dataset=data/toy method=vep steps=500 "
        "sampler.v_thresh=0.05`. Runs unchanged under torchrun.",
        "vep_torchrl.pretrain:PretrainConfig",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in run_dir from its newest checkpoint")
    p.add_argument("--list", action="store_true", help="list the methods and their defaults")
    p.set_defaults(func=commands.cmd_pretrain)

    p = _config_command(
        sub,
        "train",
        "train PPO through a frozen (pretrained or random) or end-to-end encoder, or on states",
        "Train PPO on an Atari shooter, a city, an ant maze or a toy task, e.g. `vep train env=atari:Phoenix "
        "encoder=runs/vep_si/encoder ppo.total_frames=200000` (encoder: a checkpoint folder, "
        "random, e2e, or none for state-based heads such as `env=antgoto:empty7x7`, the ant's "
        "waypoint follower; ppo.* reach PPOConfig; env_kwargs.* reach the env).",
        "vep_torchrl.rl:TrainConfig",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in run_dir from its newest checkpoint")
    p.set_defaults(func=commands.cmd_train)

    p = _config_command(
        sub,
        "experiment",
        "collect, pretrain every method, train PPO per (method, game, seed), report; resumable",
        "Run a transfer experiment, e.g. `vep experiment --config examples/configs/atari_paper.yaml`; "
        "finished steps are skipped, interrupted ones resume.",
        "vep_torchrl.experiment:ExperimentConfig",
    )
    p.set_defaults(func=commands.cmd_experiment)

    p = sub.add_parser("demo", help="the built-in smoke-scale experiment (minutes on a 2-core CPU)")
    p.config_class = "vep_torchrl.experiment:ExperimentConfig"
    p.add_argument("overrides", nargs="*", help="key=value settings of the experiment (see vep experiment)")
    p.add_argument("--run-dir", default="runs/demo")
    p.set_defaults(func=commands.cmd_demo)

    p = sub.add_parser("report", help="tables and plots of an experiment's PPO runs")
    p.add_argument("run_dir")
    p.add_argument("--fraction", type=number_arg(low=0, high=1, low_open=True), default=0.8, help="sample efficiency: fraction of the best final return")
    p.set_defaults(func=commands.cmd_report)
    for p in sub.choices.values():  # --debug after the subcommand too; SUPPRESS keeps one given before it
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback of an error")
        p.add_argument("--plugin", action="append", default=[], dest="plugins", metavar="MODULE",
                       help="import a module (or .py file) that registers methods, samplers, losses, encoders or suites "
                            "first (repeatable; docs/extending.md)")
    return parser


def _is_override(arg: str) -> bool:
    return "=" in arg and not arg.startswith("-")


def parse_args(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> argparse.Namespace:
    """The command line parsed, ``key=value`` overrides and flags in any order
    (``vep pretrain steps=5 --resume dataset=X``): argparse's ``nargs="*"`` positional takes
    only the first run of overrides, so the later ones (left over) join it, in order.
    Raises :class:`UsageError` on anything else left over, or on what argparse refuses.

    ``--plugin`` modules, before or after the subcommand, are gathered in ``plugins``; a
    configured subcommand (``pretrain``, ``train``, ``experiment``, ``demo``) also gets them
    as a last ``plugins=[...]`` override, so that its config records them.

    Args:
        argv: the arguments after ``vep`` (``None``: ``sys.argv[1:]``, as argparse reads it).
        parser: the parser to use (default: a new :func:`build_parser`).

    Returns:
        The parsed ``argparse.Namespace`` (``command``, ``func``, ``plugins``, and for a
        configured subcommand ``overrides``).

    Examples:
        >>> from vep_torchrl.cli import parse_args
        >>> args = parse_args(["pretrain", "steps=5", "--resume", "dataset=data/toy", "--plugin", "my_mod"])
        >>> args.command, args.resume, args.plugins
        ('pretrain', True, ['my_mod'])
        >>> args.overrides
        ['steps=5', 'dataset=data/toy', 'plugins=["my_mod"]']
        >>> parse_args(["inspect", "data/toy", "--nope"])
        Traceback (most recent call last):
        ...
        vep_torchrl.cli.parser.UsageError: vep inspect: unrecognized arguments: --nope ...
    """
    parser = parser or build_parser()
    args, extras = parser.parse_known_args(argv)
    # --plugin before or after the subcommand; a configured command records them in its config
    args.plugins = list(dict.fromkeys([*getattr(args, "plugins_first", []), *getattr(args, "plugins", [])]))
    if hasattr(args, "overrides"):
        args.overrides = [*args.overrides, *(a for a in extras if _is_override(a))]
        extras = [a for a in extras if not _is_override(a)]
        if args.plugins:
            args.overrides.append(f"plugins=[{', '.join(json.dumps(p) for p in args.plugins)}]")
    if extras:
        prog = f"{parser.prog} {args.command}"
        raise UsageError(f"{prog}: unrecognized arguments: {' '.join(extras)} (see `{prog} --help`)")
    return args
