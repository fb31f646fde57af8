"""The ``vep`` command line: one command, a subcommand per stage (DESIGN.md section 8)."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

__all__ = ["build_parser", "main", "parse_args"]

DEBUG_ENV = "VEP_DEBUG"


class UsageError(Exception):
    """A command line argparse refused (the ``vep`` command exits 2 with its one-line message)."""


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` instead of printing the
    usage and exiting, so that :func:`main` reports them on one line."""

    def error(self, message: str):
        raise UsageError(f"{self.prog}: {message} (see `{self.prog} --help`)")


def _bar(count: int, peak: int, width: int = 30) -> str:
    return "#" * (round(width * count / peak) if peak else 0)


def _print_summary(summary: dict, value_config: dict | None, out) -> None:
    print(
        f"frames {summary['frames']}  episodes {summary['episodes']}  frame shape "
        f"{tuple(summary['frame_shape'])}",
        file=out,
    )
    print(f"keys: {', '.join(summary['keys'])}", file=out)
    header = f"{'task':<20} {'frames':>9} {'episodes':>8} {'ep len':>8} {'return':>8} {'rewarded':>9} {'ep w/ rew':>9}"
    if value_config is not None:
        header += f" {'valued':>9}"
    print(header, file=out)
    for t in summary["tasks"]:
        line = (
            f"{t['task']:<20} {t['frames']:>9} {t['episodes']:>8} {t['episode_length_mean']:>8.1f} "
            f"{t['episode_return_mean']:>8.2f} {t['rewarded_frames']:>9} {t['episodes_with_reward']:>9}"
        )
        if value_config is not None:
            line += f" {t.get('valued_frames', 0):>9}"
        print(line, file=out)
    print(f"{'episode returns':<20} {'min':>9} {'25%':>8} {'median':>8} {'75%':>8} {'max':>9}", file=out)
    for t in summary["tasks"]:
        q = t.get("episode_return_quantiles")
        if q:
            print(f"{t['task']:<20} {q['min']:>9.1f} {q['q25']:>8.1f} {q['median']:>8.1f} {q['q75']:>8.1f} {q['max']:>9.1f}", file=out)
    if value_config is None:
        print("values: none (add them with `vep values PATH --gamma 0.95`)", file=out)
        return
    print(f"values: {json.dumps(value_config, sort_keys=True)}", file=out)
    for t in summary["tasks"]:
        hist = t.get("value_histogram")
        if not hist:
            continue
        print(f"value histogram of {t['task']} (frames with value > 0):", file=out)
        peak = max(hist["counts"])
        for lo, hi, c in zip(hist["edges"][:-1], hist["edges"][1:], hist["counts"], strict=True):
            print(f"  ({lo:4.2f}, {hi:4.2f}] {c:>9} {_bar(c, peak)}", file=out)


def _cmd_inspect(args) -> int:
    from .data import OfflineDataset

    ds = OfflineDataset.load(args.path)  # refuses unsafe entries and files of the wrong size
    problems = ds.validate()
    files = ds.verify(checksums=args.verify)  # every file's size, and with --verify its SHA-256
    summary = ds.summary(bins=args.bins)
    _print_summary(summary, ds.value_config, sys.stdout)
    if args.json:
        report = {"path": str(ds.path), "summary": summary, "values": ds.value_config,
                  "problems": [{"key": p.key, "cause": p.cause} for p in problems], "files": files}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2))
        print(f"summary written to {args.json}")
    if problems or files:
        print(f"\n{len(problems) + len(files)} problem(s):", file=sys.stderr)
        for p in [*problems, *files]:
            print(f"  {p}", file=sys.stderr)
        return 1
    print("valid: no problems found" + (" (every file's SHA-256 verified)" if args.verify else ""))
    return 0


def _cmd_values(args) -> int:
    from .data import OfflineDataset

    ds = OfflineDataset.load(args.path)
    ds.add_values(
        args.gamma,
        reset_on_reward=args.reset_on_reward,
        binarize=not args.raw_rewards,
        normalize=args.normalize,
        allow_open_end=args.allow_open_end,
    )
    v = ds.data.get("mc_value")
    print(
        f"wrote mc_value for {len(ds)} frames ({int((v > 0).sum())} with value > 0, max "
        f"{float(v.max()):.4g}) to {ds.path / 'values'}"
    )
    return 0


def _cmd_toy(args) -> int:
    from .data import make_toy_dataset

    ds = make_toy_dataset(args.tasks, args.episodes, seed=args.seed, max_steps=args.max_steps, path=args.path)
    print(f"wrote {ds}")
    return 0


def _cmd_import(args) -> int:
    from .data import import_d4rl_atari, import_dqn_replay, import_torchrl_dataset

    if args.format == "d4rl-atari":
        if not args.game:
            print("error: d4rl-atari needs --game (the folder name under SOURCE)", file=sys.stderr)
            return 2
        ds = import_d4rl_atari(args.source, args.game, args.path, runs=args.runs, epochs=args.epochs,
                               drop_padding=not args.keep_padding)
    elif args.format == "dqn-replay":
        ds = import_dqn_replay([args.source], args.path, task=args.task or Path(args.source).name,
                               checkpoints=args.epochs, drop_padding=not args.keep_padding)
    else:
        ds = import_torchrl_dataset(args.source, args.path, task=args.task, pixels_key=args.pixels_key)
    print(f"wrote {ds}")
    return 0


def _cmd_collect(args) -> int:
    from .collect import collect_ant_maze, collect_atari, collect_street_nav
    from .config import _parse
    from .data import OfflineDataset

    nav = args.benchmark == "nav"
    policy = _parse(args.policy or {"nav": "{kind: route}", "ant": "{kind: trot}"}.get(args.benchmark, "{kind: random}"))
    if not isinstance(policy, dict):
        raise ValueError(f"--policy must be a mapping such as '{{kind: sticky, repeat: 0.8}}', got {args.policy!r}.")
    env_kwargs = _parse(args.env_kwargs)
    if not isinstance(env_kwargs, dict):
        raise ValueError(f"--env-kwargs must be a mapping such as '{{start_radius: 5}}', got {args.env_kwargs!r}.")
    if args.benchmark == "ant":
        collect_ant_maze(args.path, args.tasks or ["empty7x7", "medium7x7a"], args.frames, policy=policy, env_kwargs=env_kwargs,
                         workers=args.workers, chunk_frames=args.chunk_frames, seed=args.seed, resume=args.resume)
    elif nav:
        collect_street_nav(args.path, args.tasks or ["WallStreet", "UnionSquare"], args.frames, policy=policy,
                           env_kwargs=env_kwargs, workers=args.workers, chunk_frames=args.chunk_frames, seed=args.seed,
                           resume=args.resume)
    else:
        if env_kwargs:
            raise ValueError("--env-kwargs is for --benchmark nav or ant; Atari takes --sticky-actions.")
        collect_atari(args.path, args.tasks or ["SpaceInvaders", "DemonAttack"], args.frames, policy=policy,
                      num_envs=args.envs, workers=args.workers, sticky_actions=args.sticky_actions,
                      chunk_frames=args.chunk_frames, seed=args.seed, resume=args.resume)
    ds = OfflineDataset.load(args.path)
    try:
        ds.add_values(gamma=args.gamma, reset_on_reward=True)  # the authors' values (REFERENCE.md section 1)
    except ValueError as err:  # e.g. a task without a single reward: the data stays, without values
        print(f"warning: no Monte Carlo values added: {err}", file=sys.stderr)
    summary = ds.summary(bins=10)
    _print_summary(summary, ds.value_config, sys.stdout)
    if args.benchmark == "ant":  # the dataset reward is 1 on reaching the goal
        for task in summary["tasks"]:
            print(f"{task['task']}: success {task['terminated_episodes']}/{task['episodes']} episodes "
                  f"({task['terminated_episodes'] / max(task['episodes'], 1):.0%}), mean length {task['episode_length_mean']:.0f} steps")
    out = Path(args.path) / "collect_summary.json"
    out.write_text(json.dumps({"summary": summary, "values": ds.value_config, "policy": policy}, indent=2))
    print(f"wrote {args.path}; summary in {out}")
    return 0


def _cmd_evaluate(args) -> int:
    from .data import OfflineDataset
    from .diagnostics import evaluate_encoders
    from .models import load_encoder

    ds = OfflineDataset.load(args.dataset)
    names = ds.task_names
    for name in args.fit_tasks or []:
        if name not in names:
            raise ValueError(f"unknown task {name!r} in --fit-tasks; the dataset has {names}.")
    fit = [names.index(n) for n in args.fit_tasks] if args.fit_tasks else list(range(len(names)))
    encoders = {}
    for path in [args.encoder, *args.compare]:
        label = Path(path).name if Path(path).name != "encoder" else Path(path).parent.name
        encoders[label] = load_encoder(path)
    report = evaluate_encoders(encoders, ds, fit, args.out, frames_per_task=args.frames_per_task, seed=args.seed)
    print(f"{'encoder':<16} {'value probe R² (fit / unseen)':>30} {'NN value error ratio':>21} {'task acc (chance)':>18} {'smoothness':>11}")
    for label, r in report["encoders"].items():
        p, a, t, s = r["value_probe"], r["cross_task_alignment"], r["task_identifiability"], r["temporal_smoothness"]
        print(f"{label:<16} {p['r2_fit_tasks']:>14.3f} / {p['r2_unseen_tasks']:<13.3f} {a['mean_ratio']:>21.3f} "
              f"{t['accuracy']:>9.3f} ({t['chance']:.2f}) {s['ratio']:>11.3f}")
    print(f"written to {args.out} (diagnostics.json, tsne.png)")
    return 0


def _cmd_pretrain(args) -> int:
    from .pretrain import METHODS, PretrainConfig, Pretrainer

    if args.list:
        for name, method in sorted(METHODS.items()):
            print(f"{name:<14} {method.description}")
            print(f"{'':<14} sampler {method.sampler.__name__}({method.sampler_kwargs}), loss {method.loss.__name__}({method.loss_kwargs})")
        return 0
    config = PretrainConfig.load(args.config, args.overrides)
    summary = Pretrainer(config, resume=args.resume).run()
    if os.environ.get("RANK", "0") == "0":
        final = summary["final"].get("loss", float("nan"))
        print(f"{summary['steps']} steps, final loss {final:.4f}; encoder in {summary['encoder']}")
    return 0


def _cmd_train(args) -> int:
    from .rl import TrainConfig, run_training

    config = TrainConfig.load(args.config, args.overrides)
    metrics = run_training(config, resume=args.resume)
    ev = metrics["evaluation"]
    line = f"{metrics['frames']} frames in {metrics['seconds']:.0f} s"
    if ev is not None:
        line += f"; evaluation over {ev['episodes']} episodes: mean return {ev['mean_return']:.3f}"
    print(f"{line}; outputs in {config.run_dir}")
    return 0


def _print_report(report: dict, started: float) -> None:
    import time

    print()
    print(report["markdown"])
    print(f"report in {Path(report['run_dir']) / 'report'} (report.md, report.json, curves.png, finals.png); "
          f"{time.perf_counter() - started:.0f} s")


def _cmd_experiment(args) -> int:
    import time

    from .experiment import ExperimentConfig, run_experiment

    started = time.perf_counter()
    _print_report(run_experiment(ExperimentConfig.load(args.config, args.overrides)), started)
    return 0


def _cmd_demo(args) -> int:
    import time

    from .experiment import ExperimentConfig, run_experiment

    started = time.perf_counter()
    print("vep demo: DemonAttack + SpaceInvaders -> Phoenix; VEP, TCN and a frozen random encoder; smoke scale")
    _print_report(run_experiment(ExperimentConfig.load(None, [f"run_dir={args.run_dir}", *DEMO, *args.overrides])), started)
    return 0


#: the demo over the experiment defaults: a briefly trained agent per source game plays half
#: of the data (its final and half-way snapshots), random play the rest; pretraining runs the
#: online value probe on held-out episodes; the diagnostics' held-out data is random play
#: (an agent for it would mean training one on the target game too)
DEMO = (
    "behaviour={encoder: random, ppo: {total_frames: 65536}, checkpoint_every: 32768, keep_checkpoints: 3, eval_episodes: 2}",
    "collect.policy={kind: mixture, weights: [1, 1, 2], components: [{kind: epsilon_greedy, run: behaviour, epsilon: 0.05}, "
    "{kind: epsilon_greedy, run: behaviour, epsilon: 0.05, checkpoint: 32768}, {kind: random}]}",
    "diagnostics.policy={kind: random}",
    "pretrain.probe={every: 100}",
)


def _cmd_report(args) -> int:
    import time

    from .report import make_report

    _print_report(make_report(args.run_dir, fraction=args.fraction), time.perf_counter())
    return 0


def _config_command(sub, name: str, help: str, description: str) -> argparse.ArgumentParser:
    """A subcommand configured by a YAML file (--config) and key=value overrides; flags and
    overrides mix in any order (:func:`parse_args`)."""
    p = sub.add_parser(name, help=help, description=f"{description} Settings come from --config and key=value overrides, "
                       "given in any order with the flags.")
    p.add_argument("overrides", nargs="*", help="key=value settings (dotted keys reach sections)")
    p.add_argument("--config", help="a YAML file of settings (overrides win)")
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vep", description="Value Explicit Pretraining for TorchRL.",
                     epilog=f"Errors are one line (exit 2: bad arguments or config; 1: a failure while running); "
                            f"--debug (or {DEBUG_ENV}=1) shows the traceback.")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("inspect", help="summarise and validate a dataset (exit 1 on problems)")
    p.add_argument("path")
    p.add_argument("--bins", type=int, default=10, help="value histogram bins")
    p.add_argument("--json", help="also write the summary and problems to this JSON file")
    p.add_argument("--verify", action="store_true", help="also check every file's SHA-256 against its manifest (reads everything)")
    p.set_defaults(func=_cmd_inspect)

    p = sub.add_parser("values", help="compute Monte Carlo values (paper Eq. 3) into a dataset")
    p.add_argument("path")
    p.add_argument("--gamma", type=float, default=0.95)
    p.add_argument("--reset-on-reward", action="store_true",
                   help="stop each return at the next rewarded frame (the authors' Atari values)")
    p.add_argument("--raw-rewards", action="store_true", help="use raw rewards instead of binarised ones")
    p.add_argument("--normalize", action="store_true", help="scale values into (0, 1] per task")
    p.add_argument("--allow-open-end", action="store_true",
                   help="treat a final episode without done as truncated")
    p.set_defaults(func=_cmd_values)

    p = sub.add_parser("toy", help="generate the toy dataset (value visible in the frames)")
    p.add_argument("path")
    p.add_argument("--tasks", type=int, default=2)
    p.add_argument("--episodes", type=int, default=20, help="episodes per task")
    p.add_argument("--max-steps", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_toy)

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
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("collect", help="collect unlabeled data from behaviour policies (Atari shooters, city navigation)")
    p.add_argument("path", help="the new dataset folder")
    p.add_argument("--benchmark", choices=["atari", "nav", "ant"], default="atari")
    p.add_argument("--games", "--cities", "--mazes", "--tasks", dest="tasks", nargs="+",
                   help="one task each: suite games (default SpaceInvaders DemonAttack), cities (default WallStreet "
                        "UnionSquare) or ant mazes (default empty7x7 medium7x7a)")
    p.add_argument("--frames", type=int, default=20_000, help="frames per task (whole episodes)")
    p.add_argument("--policy",
                   help="behaviour policy as YAML. Atari: {kind: random} (default), {kind: sticky, repeat: 0.8}, "
                        "{kind: epsilon_greedy, run: DIR}, {kind: mixture, components: [...], weights: [...]}. "
                        "nav: {kind: route} (default; options waypoints, length: [lo, hi], completion, min_return) "
                        "or {kind: random}. ant: {kind: trot} (default; options detour, noise) or {kind: random}")
    p.add_argument("--env-kwargs", default="{}",
                   help="nav: StreetNavEnv settings as YAML, e.g. '{start_radius: 5}'; ant: AntMaze settings, e.g. '{style: 3}'")
    p.add_argument("--envs", type=int, default=8, help="Atari: envs stepped together")
    p.add_argument("--workers", type=int, default=1, help="processes playing (Atari: each with envs / workers envs)")
    p.add_argument("--sticky-actions", type=float, default=0.0, help="Atari: ALE's repeat-action probability")
    p.add_argument("--chunk-frames", type=int, default=20_000, help="frames per atomically committed chunk")
    p.add_argument("--gamma", type=float, default=0.95, help="for the Monte Carlo values added at the end")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resume", action="store_true", help="continue an interrupted collection in PATH")
    p.set_defaults(func=_cmd_collect)

    p = sub.add_parser("evaluate", help="diagnose frozen encoders offline: value probe, alignment, task, t-SNE")
    p.add_argument("encoder", help="an encoder checkpoint folder")
    p.add_argument("dataset", help="a dataset with values (held-out data, ideally)")
    p.add_argument("--compare", nargs="*", default=[], help="more encoders, measured and mapped side by side")
    p.add_argument("--fit-tasks", nargs="*", help="tasks the value probe is fit on (default all); the others are unseen")
    p.add_argument("--frames-per-task", type=int, default=2000)
    p.add_argument("--out", default="runs/evaluate")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_evaluate)

    p = _config_command(
        sub,
        "pretrain",
        "pretrain an encoder (vep, vep_temporal, tcn, vip, som, vr)",
        "Pretrain an encoder, e.g. `vep pretrain dataset=data/toy method=vep steps=500 "
        "sampler.v_thresh=0.05`. Runs unchanged under torchrun.",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in run_dir from its newest checkpoint")
    p.add_argument("--list", action="store_true", help="list the methods and their defaults")
    p.set_defaults(func=_cmd_pretrain)

    p = _config_command(
        sub,
        "train",
        "train PPO through a frozen (pretrained or random) or end-to-end encoder, or on states",
        "Train PPO on an Atari shooter, a city, an ant maze or a toy task, e.g. `vep train env=atari:Phoenix "
        "encoder=runs/vep_si/encoder ppo.total_frames=200000` (encoder: a checkpoint folder, "
        "random, e2e, or none for state-based heads such as `env=antgoto:empty7x7`, the ant's "
        "waypoint follower; ppo.* reach PPOConfig; env_kwargs.* reach the env).",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in run_dir from its newest checkpoint")
    p.set_defaults(func=_cmd_train)

    p = _config_command(
        sub,
        "experiment",
        "collect, pretrain every method, train PPO per (method, game, seed), report; resumable",
        "Run a transfer experiment, e.g. `vep experiment --config examples/configs/atari_paper.yaml`; "
        "finished steps are skipped, interrupted ones resume.",
    )
    p.set_defaults(func=_cmd_experiment)

    p = sub.add_parser("demo", help="the built-in smoke-scale experiment (minutes on a 2-core CPU)")
    p.add_argument("overrides", nargs="*", help="key=value settings of the experiment (see vep experiment)")
    p.add_argument("--run-dir", default="runs/demo")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("report", help="tables and plots of an experiment's PPO runs")
    p.add_argument("run_dir")
    p.add_argument("--fraction", type=float, default=0.8, help="sample efficiency: fraction of the best final return")
    p.set_defaults(func=_cmd_report)
    for p in sub.choices.values():  # --debug after the subcommand too; SUPPRESS keeps one given before it
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show the traceback of an error")
    return parser


def _is_override(arg: str) -> bool:
    return "=" in arg and not arg.startswith("-")


def parse_args(argv: list[str] | None = None, parser: argparse.ArgumentParser | None = None) -> argparse.Namespace:
    """The command line parsed, ``key=value`` overrides and flags in any order
    (``vep pretrain steps=5 --resume dataset=X``): argparse's ``nargs="*"`` positional takes
    only the first run of overrides, so the later ones (left over) join it, in order.
    Raises :class:`UsageError` on anything else left over, or on what argparse refuses."""
    parser = parser or build_parser()
    args, extras = parser.parse_known_args(argv)
    if hasattr(args, "overrides"):
        args.overrides = [*args.overrides, *(a for a in extras if _is_override(a))]
        extras = [a for a in extras if not _is_override(a)]
    if extras:
        prog = f"{parser.prog} {args.command}"
        raise UsageError(f"{prog}: unrecognized arguments: {' '.join(extras)} (see `{prog} --help`)")
    return args


def _one_line(text: str) -> str:
    """``text`` on one line: lines joined by a space after punctuation, else by "; "."""
    out = ""
    for line in (part.strip() for part in text.splitlines()):
        if not line:
            continue
        out = line if not out else out + (" " if out[-1] in ".:;,!?" else "; ") + line
    return out


def _message(err: BaseException) -> str:
    """What ``err`` says, on one line; a ``KeyError``'s own text, not its quoted ``repr``."""
    if isinstance(err, KeyError) and len(err.args) == 1 and isinstance(err.args[0], str):
        text = err.args[0]
        if text and not any(c.isspace() for c in text):  # a bare key, not a sentence
            text = f"missing key {text!r}"
    else:
        text = str(err)
    return _one_line(text) or type(err).__name__


def _debugging(argv: list[str]) -> bool:
    return os.environ.get(DEBUG_ENV, "").strip().lower() in ("1", "true", "yes", "on") or "--debug" in argv


def main(argv: list[str] | None = None) -> int:
    """Run the ``vep`` command; returns the exit status.

    Every error is one line on stderr, ``error: <what is wrong and what to do>``: exit 2 for
    bad arguments or config (argparse errors, ``ValueError``, ``KeyError``, ``TypeError``,
    ``FileNotFoundError``, ``FileExistsError``, YAML errors), 1 for failures while running
    (:mod:`vep_torchrl.errors`, other ``OSError`` and ``RuntimeError``, and anything
    unexpected), 130 on Ctrl-C. ``--debug`` (before or after the subcommand) or
    ``VEP_DEBUG=1`` re-raises instead, showing the traceback.
    """
    import yaml

    argv = list(sys.argv[1:] if argv is None else argv)
    debug = _debugging(argv)
    try:
        args = parse_args(argv)
    except UsageError as err:
        print(f"error: {_message(err)}", file=sys.stderr)
        return 2
    debug = debug or bool(getattr(args, "debug", False))
    try:
        return args.func(args)
    except KeyboardInterrupt:
        if debug:
            raise
        print("error: interrupted (Ctrl-C); what was committed is kept: pretrain, train and collect continue with "
              "--resume, experiment by running it again", file=sys.stderr)
        return 130
    except (FileNotFoundError, FileExistsError, ValueError, KeyError, TypeError, yaml.YAMLError) as err:
        if debug:
            raise
        print(f"error: {_message(err)}", file=sys.stderr)
        return 2
    except (OSError, RuntimeError) as err:  # vep_torchrl.errors.*, a full disk, a lock held elsewhere...
        if debug:
            raise
        print(f"error: {_message(err)}", file=sys.stderr)
        return 1
    except Exception as err:
        if debug:
            raise
        print(f"error: unexpected {type(err).__name__}: {_message(err)} (rerun with --debug for the traceback)",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
