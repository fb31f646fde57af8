"""What each ``vep`` subcommand does with its parsed arguments (``cmd_<name>``); the
packages they drive are imported inside, so that ``vep --help`` stays fast."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

__all__ = ["DEMO"]


def _bar(count: int, peak: int, width: int = 30) -> str:
    return "#" * (round(width * count / peak) if peak else 0)


def _print_summary(summary: dict, value_config: dict | None, out) -> None:
    from ..data.schema import shown

    summary = {**summary, "tasks": [{**t, "task": shown(t["task"])} for t in summary["tasks"]]}  # names from a file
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


def cmd_inspect(args) -> int:
    from ..data import OfflineDataset

    ds = OfflineDataset.load(args.path)  # refuses unsafe entries and files of the wrong size
    problems = ds.validate()
    files = ds.verify(checksums=args.verify)  # every file's size, and with --verify its SHA-256
    summary = ds.summary(bins=args.bins)
    _print_summary(summary, ds.value_config, sys.stdout)
    if args.json:
        report = {"path": str(ds.path), "summary": summary, "values": ds.value_config,
                  "problems": [{"key": p.key, "cause": p.cause} for p in problems], "files": files}
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        from ..data.schema import strict_json

        Path(args.json).write_text(strict_json(report, indent=2))
        print(f"summary written to {args.json}")
    if problems or files:
        print(f"\n{len(problems) + len(files)} problem(s):", file=sys.stderr)
        for p in [*problems, *files]:
            print(f"  {p}", file=sys.stderr)
        return 1
    print("valid: no problems found" + (" (every file's SHA-256 verified)" if args.verify else ""))
    return 0


def cmd_values(args) -> int:
    from ..data import OfflineDataset

    ds = OfflineDataset.load(args.path).check(values=False)  # the values are about to be replaced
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


def cmd_toy(args) -> int:
    from ..data import make_toy_dataset

    ds = make_toy_dataset(args.tasks, args.episodes, seed=args.seed, max_steps=args.max_steps, path=args.path)
    print(f"wrote {ds}")
    return 0


def cmd_import(args) -> int:
    from ..data import import_d4rl_atari, import_dqn_replay, import_torchrl_dataset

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
    # what an importer wrote passes vep inspect's checks before it is announced (the files
    # stay, for `vep inspect` to list every problem)
    ds.check()
    print(f"wrote {ds}")
    return 0


def cmd_collect(args) -> int:
    import time

    from ..config import _parse
    from ..data import OfflineDataset
    from ..data.dataset import VALUES_DIR
    from ..data.schema import METADATA_FILE, shown, write_json_atomic
    from ..data.validation import episode_returns
    from ..data.values import MonteCarloValue
    from ..suite import get_suite

    suite = get_suite(args.benchmark)
    if suite.collect is None:
        raise ValueError(f"the {suite.name} suite has no collector; --benchmark takes a suite with demonstrations.")
    policy = _parse(args.policy) if args.policy else dict(suite.collect_defaults.get("policy", {}))
    if not isinstance(policy, dict):
        raise ValueError(f"--policy must be a mapping such as '{{kind: sticky, repeat: 0.8}}', got {args.policy!r}.")
    options = {"env_kwargs": _parse(args.env_kwargs) if args.env_kwargs else None,
               "num_envs": args.envs, "sticky_actions": args.sticky_actions}
    if options["env_kwargs"] is not None and not isinstance(options["env_kwargs"], dict):
        raise ValueError(f"--env-kwargs must be a mapping such as '{{start_radius: 5}}', got {args.env_kwargs!r}.")
    takes = suite.collect_arguments()
    for name, flag in (("env_kwargs", "--env-kwargs"), ("num_envs", "--envs"), ("sticky_actions", "--sticky-actions")):
        if options[name] is not None and name not in takes:
            raise ValueError(f"{flag} is not a setting of the {suite.name} collector (it takes {takes}).")
    options = {k: v for k, v in options.items() if v is not None}
    out = Path(args.path) / "collect_summary.json"
    finished = args.resume and (Path(args.path) / METADATA_FILE).exists()  # by an earlier request
    start = time.perf_counter()
    # a finished dataset is checked against this request (games, policy, seed, frames...): it returns at once or refuses
    suite.collect(args.path, args.tasks or list(suite.default_tasks), args.frames, policy=policy, workers=args.workers,
                  chunk_frames=args.chunk_frames, seed=args.seed, resume=args.resume, **options)
    seconds = time.perf_counter() - start
    ds = OfflineDataset.load(args.path)
    values = {"gamma": args.gamma, "reset_on_reward": True}  # the authors' values (docs/reference.md, The authors' code)
    if finished and ds.has_values:  # values this request did not write are the user's: never recomputed
        wanted = MonteCarloValue(**values).config()
        changed = sorted(k for k in set(wanted) | set(ds.value_config) if wanted.get(k) != ds.value_config.get(k))
        if changed:
            detail = ", ".join(f"{k} {ds.value_config.get(k)!r}" for k in changed)
            asked = ", ".join(f"{k} {wanted.get(k)!r}" for k in changed)
            raise ValueError(f"--resume: {ds.path / VALUES_DIR} holds values computed with {detail}, and this request asks "
                             f"for {asked}: pass the same --gamma to finish the collection, or recompute the values with "
                             f"`vep values {ds.path}` (nothing was changed).")
    else:
        try:
            ds.add_values(**values)
        except ValueError as err:  # e.g. a task without a single reward: the data stays, without values
            print(f"warning: no Monte Carlo values added: {err}", file=sys.stderr)
    summary = ds.summary(bins=10)
    _print_summary(summary, ds.value_config, sys.stdout)
    for task in summary["tasks"]:  # goals reached (navigation, ant mazes) or games over (Atari)
        print(f"{shown(task['task'])}: {task['terminated_episodes']}/{task['episodes']} episodes terminated "
              f"({task['terminated_episodes'] / max(task['episodes'], 1):.0%}), mean length {task['episode_length_mean']:.0f} steps")
    returns = episode_returns(summary)  # the summary tables above print the same per task
    # a resumed run wrote only part of the frames it finds: its rate would be meaningless
    speed = None if args.resume else len(ds) / seconds
    print(f"policy {json.dumps(policy)}: collected in {seconds:.1f} s"
          + (f", {speed:.0f} frames/s" if speed else " (resumed: no frames/s)"))
    if finished and out.exists():
        print(f"{args.path} was already complete: nothing was written; summary in {out}")
        return 0
    # "timing" is the one part of the file that differs between two runs of the same collection
    write_json_atomic(out, {"summary": summary, "values": ds.value_config, "policy": policy, "returns": returns,
                            "timing": {"seconds": seconds, "frames_per_second": speed}})
    print(f"wrote {args.path}; summary in {out}")
    return 0


def cmd_evaluate(args) -> int:
    from ..data import OfflineDataset
    from ..devices import resolve_device
    from ..diagnostics import evaluate_encoders
    from ..models import load_encoder

    device = resolve_device(args.device, "--device")
    ds = OfflineDataset.load(args.dataset).check()
    names = ds.task_names
    for name in args.fit_tasks or []:
        if name not in names:
            raise ValueError(f"unknown task {name!r} in --fit-tasks; the dataset has {names}.")
    fit = [names.index(n) for n in args.fit_tasks] if args.fit_tasks else list(range(len(names)))
    encoders = {}
    for path in [args.encoder, *args.compare]:
        label = Path(path).name if Path(path).name != "encoder" else Path(path).parent.name
        encoders[label] = load_encoder(path, map_location=device)
    report = evaluate_encoders(encoders, ds, fit, args.out, frames_per_task=args.frames_per_task, seed=args.seed,
                               triplets=args.triplets, v_thresh=args.v_thresh)
    ceiling = report["state_ceiling"]
    print("state ceiling (trees on the simulator state, same held-out frames): "
          + (f"R² {ceiling['r2']:.3f}" if ceiling["available"] else f"none: {ceiling['reason']}"))
    print(f"{'encoder':<16} {'value probe R² (fit / unseen)':>30} {'of ceiling':>10} {'triplet acc (cos)':>18} "
          f"{'NN value error ratio':>21} {'task acc (chance)':>18} {'smoothness':>11}")
    for label, r in report["encoders"].items():
        p, a, t, s = r["value_probe"], r["cross_task_alignment"], r["task_identifiability"], r["temporal_smoothness"]
        acc = r.get("triplet_accuracy", {"euclidean": float("nan"), "cosine": float("nan")})
        print(f"{label:<16} {p['r2_fit_tasks']:>14.3f} / {p['r2_unseen_tasks']:<13.3f} {p['r2_of_ceiling']:>10.2f} "
              f"{acc['euclidean']:>10.3f} ({acc['cosine']:.3f}) {a['mean_ratio']:>21.3f} "
              f"{t['accuracy']:>9.3f} ({t['chance']:.2f}) {s['ratio']:>11.3f}")
    print(f"written to {args.out} (diagnostics.json, tsne.png)")
    return 0


def cmd_pretrain(args) -> int:
    from ..pretrain import METHODS, PretrainConfig, Pretrainer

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


def cmd_train(args) -> int:
    from ..rl import TrainConfig, run_training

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


def cmd_experiment(args) -> int:
    import time

    from ..experiment import ExperimentConfig, run_experiment

    started = time.perf_counter()
    _print_report(run_experiment(ExperimentConfig.load(args.config, args.overrides)), started)
    return 0


def cmd_demo(args) -> int:
    import time

    from ..experiment import ExperimentConfig, run_experiment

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


def cmd_report(args) -> int:
    import time

    from ..report import make_report

    _print_report(make_report(args.run_dir, fraction=args.fraction), time.perf_counter())
    return 0
