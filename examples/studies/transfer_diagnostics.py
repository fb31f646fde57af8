"""The probe study of docs/study_atari.md ("Making VEP's objective learn") on the other two
benchmarks: city navigation and the visual ant maze (docs/navigation.md and docs/ant_maze.md,
"What the frames can tell").

Per benchmark, the sources and unseen tasks of ``BENCHMARKS``, played by the benchmark's
demonstrator (navigation: the authors' route generator; ant maze: the trot with detours and
action noise, in DMC-VB's training styles), values gamma 0.95 per reward segment. Stages, each
skipped when its output exists (so the script can be rerun and extended, and several
processes can run parts of one stage side by side):

1. data: the sources at ``--frames`` and the unseen tasks at ``--unseen-frames`` per task,
   each recording the simulator state as ``state``; frames/s and episode returns;
2. ceiling: gradient-boosted trees on the state (and the previous frame's), fit on 80% of
   each dataset's episodes and scored on the other 20%;
3. study: every variant of ``--study`` (probe_study.STUDY) for each of ``--seeds``, with the
   online probe on held-out source episodes and on the unseen tasks (a probe fit on their own
   episodes, and their state ceiling); ``--executor ray`` runs them in parallel on Ray
   (each run's output in ``OUT/logs``).

Writes ``OUT/results.json``, ``OUT/results.md`` and ``OUT/probe_curves.png``.

    python examples/studies/transfer_diagnostics.py --benchmark nav --out runs/transfer_diagnostics/nav
    python examples/studies/transfer_diagnostics.py --benchmark ant --out runs/transfer_diagnostics/ant \\
        --study random vep vr --seeds 0
    python examples/studies/transfer_diagnostics.py --benchmark nav --stages study --executor ray --ray-num-cpus 8
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from probe_study import (
    STUDY,
    Jobs,
    Results,
    add_executor_args,
    ceiling,
    plot_curves,
    probe_splits,
    run_study,
    study_table,
)

from vep_torchrl.data import OfflineDataset
from vep_torchrl.data.schema import package_versions, write_json_atomic
from vep_torchrl.data.validation import episode_returns
from vep_torchrl.suite import get_suite

VALUES = {"gamma": 0.95, "reset_on_reward": True}
#: per benchmark: source tasks, unseen tasks, the demonstrator and its env settings, and the
#: default frames per source task
BENCHMARKS = {
    "nav": {"sources": ["WallStreet", "UnionSquare"], "unseen": ["HudsonRiver", "CMU", "Allegheny", "SouthShore"],
            "policy": {"kind": "route"}, "env_kwargs": None, "frames": 100_000},
    "ant": {"sources": ["empty7x7", "medium7x7a"], "unseen": ["medium7x7b", "easy7x7a"],
            "policy": {"kind": "trot", "detour": 0.02, "noise": 0.2},
            "env_kwargs": {"style": [2, 3, 4, 5], "start_goal": "random"}, "frames": 40_000},
}


def collect(benchmark: str, path: Path, tasks: list[str], frames: int, workers: int, seed: int) -> dict:
    """A dataset of ``tasks`` played by the benchmark's demonstrator, with values; its
    frames/s and returns (a dataset already there is kept: ``vep collect`` of the same tasks,
    frames, policy and seed gives the same)."""
    spec, info = BENCHMARKS[benchmark], path.with_suffix(".json")
    if not info.exists():
        seconds = None
        if not (path / "data").exists():
            start = time.perf_counter()
            options = {"env_kwargs": spec["env_kwargs"]} if spec["env_kwargs"] else {}
            get_suite(benchmark).collect(str(path), tasks, frames, policy=spec["policy"], workers=workers, seed=seed, **options)
            seconds = time.perf_counter() - start
        ds = OfflineDataset.load(path)
        if not ds.has_values:
            ds = ds.add_values(**VALUES)
        if seconds is None and (path / "collect_summary.json").exists():  # collected by `vep collect`
            seconds = json.loads((path / "collect_summary.json").read_text())["timing"]["seconds"]
        write_json_atomic(info, {"frames": len(ds), "seconds": seconds, "frames_per_s": len(ds) / seconds if seconds else None,
                                 "workers": workers, "policy": spec["policy"], "tasks": tasks, "seed": seed,
                                 "returns": episode_returns(ds.summary())})
    return json.loads(info.read_text())


def table(results: dict) -> str:
    lines = ["## Demonstrations: frames/s and episode returns", "",
             "| data | frames | frames/s | return per task (mean, median, episodes) |", "|---|---|---|---|"]
    for name, d in results.get("data", {}).items():
        rate = f"{d['frames_per_s']:.0f}" if d.get("frames_per_s") else "-"
        per = "; ".join(f"{t}: {r['mean']:.1f}, {r['median']:.1f} ({r['episodes']})" for t, r in d["returns"].items())
        lines.append(f"| {name} | {d['frames']} | {rate} | {per} |")
    lines += ["", "## State ceiling (trees on the state + previous state, held-out 20% of episodes)", "",
              "| data | ceiling R² | per task | frames fit | frames scored |", "|---|---|---|---|---|"]
    for name, c in results.get("ceiling", {}).items():
        if not c.get("available", True):
            lines.append(f"| {name} | none: {c['reason']} | | | |")
            continue
        per = ", ".join(f"{v:.3f}" for v in c["r2_per_task"].values())
        lines.append(f"| {name} | {c['r2']:.3f} | {per} | {c['frames_fit']} | {c['frames_scored']} |")
    if results.get("study"):
        lines += ["", "## The study: mean ± 95% interval over pretraining seeds (online probe at the last step)", ""]
        lines += study_table(results["study"])
    if results.get("splits"):
        lines += ["", "## Source probe R² over four partitions of the held-out episodes (mean over seeds; split 0 is the study's)", "",
                  "| variant | seeds | split 0 | split 1 | split 2 | split 3 | mean of splits |", "|---|---|---|---|---|---|---|"]
        for name, seeds in results["splits"].items():
            per_split = [sum(col) / len(col) for col in zip(*seeds.values(), strict=True)]
            lines.append(f"| {name} | {len(seeds)} | " + " | ".join(f"{r:.3f}" for r in per_split)
                         + f" | {sum(per_split) / len(per_split):.3f} |")
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--benchmark", choices=list(BENCHMARKS), required=True)
    parser.add_argument("--out", default=None, help="default runs/transfer_diagnostics/<benchmark>")
    parser.add_argument("--frames", type=int, default=None, help="frames per source task (default: the benchmark's)")
    parser.add_argument("--unseen-frames", type=int, default=None, help="frames per unseen task (default: a fifth of --frames, at most 20k)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--stages", nargs="*", default=["data", "ceiling", "study", "splits"],
                        help="data, ceiling, study, splits")
    parser.add_argument("--study", nargs="*", default=["random", "vep", "vep_eq1", "tcn", "vr"], choices=list(STUDY),
                        help="which variants of the study to run")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2], help="pretraining seeds of the study")
    parser.add_argument("--study-steps", type=int, default=4000, help="pretraining steps per run of the study")
    parser.add_argument("--probe-every", type=int, default=1000)
    add_executor_args(parser)
    args = parser.parse_args()
    spec = BENCHMARKS[args.benchmark]
    frames = args.frames or spec["frames"]
    unseen_frames = args.unseen_frames or min(frames // 5, 20_000)
    out = Path(args.out or f"runs/transfer_diagnostics/{args.benchmark}")
    out.mkdir(parents=True, exist_ok=True)
    store = Results(out / "results.json")
    if args.stages:  # a run without stages only redraws the table and the plot of the recorded one
        store.data.update({"config": vars(args), "versions": package_versions()})
    sources, unseen = out / f"sources_{frames // 1000}k", out / f"unseen_{unseen_frames // 1000}k"

    if "data" in args.stages:
        store.merge(["data", sources.name], collect(args.benchmark, sources, spec["sources"], frames, args.workers, 0))
        store.merge(["data", unseen.name], collect(args.benchmark, unseen, spec["unseen"], unseen_frames, args.workers, 3))
    if "ceiling" in args.stages:
        for path in (sources, unseen):
            store.merge(["ceiling", path.name], ceiling(path))
    if "study" in args.stages:
        run_study(sources, unseen, out / "runs", args.study, args.seeds, args.study_steps, args.probe_every,
                  lambda name, seed, run: store.merge(["study", name, str(seed)], run), Jobs.from_args(args, out / "logs"))
    if "splits" in args.stages:
        for name, seeds in store.data.get("study", {}).items():
            for seed in seeds:
                if seed in store.data.get("splits", {}).get(name, {}):
                    continue
                encoder = None if STUDY[name] is None else out / "runs" / f"study_{name}_seed{seed}" / "encoder"
                store.merge(["splits", name, seed], probe_splits(sources, encoder, int(seed)))
    results = store.data
    (out / "results.md").write_text(table(results))
    plot_curves({f"{args.benchmark} study (seed {seed})": {k: v[seed] for k, v in results.get("study", {}).items()
                                                            if "curve" in v.get(seed, {})}
                 for seed in sorted({s for v in results.get("study", {}).values() for s in v})[:3]} or {"no runs yet": {}},
                out / "probe_curves.png")
    print(table(results))


if __name__ == "__main__":
    main()
