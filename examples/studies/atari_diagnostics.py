"""The diagnostics on real Atari frames, and the study of VEP's objective against value
regression and the state ceiling (docs/study_atari.md, "What the frames can tell" and
"Making VEP's objective learn").

Sources SpaceInvaders and DemonAttack, values per reward segment (gamma 0.95, the authors'
Atari values); unseen Assault, BeamRider, Phoenix and Riverraid. Stages, each skipped
when its output exists (so the script can be rerun and extended, and several processes
can run parts of one stage side by side):

1. data: random+sticky play at ``--frames`` and ``--small-frames`` per game, planner play
   at ``--planner-frames`` per game and random+sticky play of the unseen games at
   ``--unseen-frames`` per game, each recording ALE RAM as ``state``; frames/s and
   episode returns per behaviour;
2. ceiling: gradient-boosted trees on RAM (and the previous step's), fit on 80% of each
   dataset's episodes and scored on the other 20%;
3. vr: value regression with and without random-shift augmentation at both data sizes,
   the online probe every ``--probe-every`` steps (held-out probe R² and its fraction of
   the ceiling, on the same held-out frames);
4. triplets: the held-out triplet accuracy of vep_eq1, mined vep, tcn, vr and a random
   encoder on the large dataset (the online probe's fixed held-out triplets);
5. search: the levers of in-batch mining (``SEARCH``: mining kind, distance, batch size,
   augmentation), each a change to ``SEARCH_BASE``, ``--search-steps`` steps, one seed
   (``--executor ray``: in parallel on Ray, as the study);
6. levers: the levers around the default vep (``LEVERS``: margin, learning rate,
   v_thresh, relative value windows, normalisation, batch size, frame stacks, budget), each a change to the study's ``vep``,
   ``--study-steps`` steps, seed 0, probed on the unseen games too;
7. sources: the paper's five shooters as sources (``MORE_SOURCES`` collected at ``--frames``
   per game and joined to the large dataset), ``--sources-study`` variants at seed 0 for
   ``--sources-steps`` steps: do more source games carry value to the unseen ones?
8. play: better play at one size: planner play against random+sticky play at
   ``--planner-frames`` per game (``--play-behaviours``, each collected where missing),
   each dataset's state ceiling, and ``--play-study`` variants for each of ``--play-seeds`` on each, probed on
   the unseen games too: does better play make value more readable, to the state and to
   the encoders?
9. study: every variant of ``STUDY`` (the default vep, vep_eq1, the authors' temporal
   variant, TCN plain and mined, value regression, a random encoder...) for each of
   ``--seeds``, with the online probe on held-out source episodes and on the unseen games
   (a probe fit on their own episodes, and their state ceiling); ``--executor ray`` runs them
   in parallel on Ray (each run's output in ``OUT/logs``).

Writes ``OUT/results.json``, ``OUT/results.md`` and ``OUT/probe_curves.png``.

    python examples/studies/atari_diagnostics.py --out runs/atari_diagnostics
    python examples/studies/atari_diagnostics.py --stages data search study
    python examples/studies/atari_diagnostics.py --stages search study --executor ray --ray-num-cpus 8
    python examples/studies/atari_diagnostics.py --stages levers sources
    python examples/studies/atari_diagnostics.py --stages sources --sources-steps 16000 --sources-study vep vr
    python examples/studies/atari_diagnostics.py --stages play --planner-frames 40000 --play-seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from probe_study import (
    STUDY,
    STUDY_BATCH,
    Jobs,
    Results,
    add_executor_args,
    ceiling,
    plot_curves,
    pretrain,
    random_encoder,
    run_study,
    study_table,
)

from vep_torchrl.collect import collect_atari
from vep_torchrl.data import OfflineDataset
from vep_torchrl.data.schema import package_versions, write_json_atomic
from vep_torchrl.data.validation import episode_returns

GAMES = ["SpaceInvaders", "DemonAttack"]
UNSEEN = ["Assault", "BeamRider", "Phoenix", "Riverraid"]
RANDOM_PLAY = {"kind": "mixture", "components": [{"kind": "random"}, {"kind": "sticky", "repeat": 0.8}], "weights": [1, 1]}
PLANNER_PLAY = {"kind": "planner", "horizon": 12, "rollouts": 1, "epsilon": 0.0}
VALUES = {"gamma": 0.95, "reset_on_reward": True}
#: the mining search (stage "search"): each setting changes SEARCH_BASE (batch-all mining by
#: value, squared distances of normalised embeddings, margin 0.2, v_thresh 0.1, batch 32, Adam 1e-3)
SEARCH_BASE = {"mining": "batch_all", "distance": "squared_euclidean", "normalize": True, "margin": 0.2, "v_thresh": 0.1}
SEARCH = {
    "batch_all": {},
    "semi_hard": {"loss": {"mining": "semi_hard"}},
    "hardest": {"loss": {"mining": "hardest"}},
    "margin_0.1": {"loss": {"margin": 0.1}},
    "margin_0.5": {"loss": {"margin": 0.5}},
    "unnormalised_margin_1": {"loss": {"normalize": False, "margin": 1.0}},
    "batch_64": {"batch_size": 64},
    # as many frames as batch_64 at 4000 steps (and batch 32 at 8000)
    "batch_128": {"batch_size": 128, "steps": 2000},
    "lr_3e-4": {"optimizer": {"name": "adam", "lr": 3e-4}},
    "v_thresh_0.05": {"loss": {"v_thresh": 0.05}, "sampler": {"v_thresh": 0.05}},
    "v_thresh_0.2": {"loss": {"v_thresh": 0.2}, "sampler": {"v_thresh": 0.2}},
    "shift": {"augment": {"kind": "shift", "pad": 4}},
    # Hermans et al. (2017) found squared distances prone to collapse; unsquared ones keep a
    # unit gradient where frames embed together
    "euclidean": {"loss": {"distance": "euclidean"}},
    "euclidean_margin_0.5": {"loss": {"distance": "euclidean", "margin": 0.5}},
    "euclidean_semi_hard": {"loss": {"distance": "euclidean", "mining": "semi_hard"}},
}
#: the levers around the default vep (stage "levers"): each changes the study's ``vep`` (batch-all
#: mining by value, Euclidean distances between L2-normalised embeddings, margin 0.2, v_thresh
#: 0.1, batch 64, Adam 1e-3), seed 0, or names another method; the study's vep seed 0 is their reference
LEVERS = {
    "margin_0.1": {"loss": {"margin": 0.1}},
    "margin_0.5": {"loss": {"margin": 0.5}},
    "lr_3e-4": {"optimizer": {"name": "adam", "lr": 3e-4}},
    "v_thresh_0.05": {"loss": {"v_thresh": 0.05}, "sampler": {"v_thresh": 0.05}},
    "v_thresh_0.2": {"loss": {"v_thresh": 0.2}, "sampler": {"v_thresh": 0.2}},
    "unnormalised_margin_1": {"loss": {"normalize": False, "margin": 1.0}},
    # as many frames as the default's 4000 steps of 64
    "batch_128": {"batch_size": 128, "steps_share": 0.5},
    "stack_4": {"frame_stack": 4},
    # positives within 30% of the larger value: within 7 steps of each other at gamma 0.95,
    # where a window of 0.1 spans 0-4 steps near a reward and 27-58 steps far from one
    "relative_0.3": {"loss": {"value_match": "relative", "v_thresh": 0.3}},
    # the curves still rise at 4000 steps
    "steps_8000": {"steps_share": 2.0},
    # value regression on the same stacks: is what stack_4 adds VEP's, or the stacks'?
    "vr_stack_4": {"method": "vr", "frame_stack": 4},
}
#: the other three of the paper's five shooters (stage "sources")
MORE_SOURCES = ["AirRaid", "Carnival", "NameThisGame"]
#: the behaviours of the stage play, with the seed of their collection (random: the small
#: dataset's, so that at its size the stage reuses it)
PLAY = {"planner": (PLANNER_PLAY, 2), "random": (RANDOM_PLAY, 1)}


def collect(path: Path, policy: dict, frames: int, workers: int, seed: int, games: list[str] = GAMES) -> dict:
    """A dataset of ``games`` under ``policy`` with values; its frames/s and returns."""
    info = path.with_suffix(".json")
    if not (path / "data").exists():
        start = time.perf_counter()
        collect_atari(str(path), games, frames, policy=policy, num_envs=2 * workers, workers=workers, seed=seed)
        seconds = time.perf_counter() - start
        ds = OfflineDataset.load(path).add_values(**VALUES)
        returns = episode_returns(ds.summary())
        write_json_atomic(info, {"frames": len(ds), "seconds": seconds, "frames_per_s": len(ds) / seconds,
                                 "workers": workers, "policy": policy, "returns": returns})
    return json.loads(info.read_text())


def table(results: dict) -> str:
    lines = ["## Behaviour: frames/s and episode returns", "",
             "| data | frames | frames/s | episode return per game (mean, median, episodes) |",
             "|---|---|---|---|"]
    for name, d in results["data"].items():
        lines.append(f"| {name} | {d['frames']} | {d['frames_per_s']:.0f} | "
                     + "; ".join(f"{g} {r['mean']:.0f}, {r['median']:.0f} ({r['episodes']} ep.)" for g, r in sorted(d["returns"].items())) + " |")
    lines += ["", "## State ceiling (trees on RAM + previous RAM, held-out 20% of episodes)", "",
              "| data | ceiling R² (both games) | SpaceInvaders | DemonAttack | frames fit | frames scored |", "|---|---|---|---|---|---|"]
    for name, c in results["ceiling"].items():
        per = c["r2_per_task"]
        lines.append(f"| {name} | {c['r2']:.3f} | {per['0']:.3f} | {per['1']:.3f} | {c['frames_fit']} | {c['frames_scored']} |")
    lines += ["", "## Pretraining runs: data size, augmentation, objectives (online probe, held-out episodes)", "",
              "| run | best probe R² (step) | of ceiling | last probe R² | probe ceiling | minutes |", "|---|---|---|---|---|---|"]
    for name, r in results["pretrain"].items():
        best, last = r["best"], r["last"]
        lines.append(f"| {name} | {best['probe_r2']:.3f} ({best['step']}) | {best.get('probe_r2_of_ceiling', float('nan')):.2f} | "
                     f"{last['probe_r2']:.3f} | {last.get('probe_state_ceiling', float('nan')):.3f} | {r['seconds'] / 60:.1f} |")
    lines += ["", "## Held-out triplet accuracy (value-matched triplets of held-out episodes, v_thresh 0.1)", "",
              "| encoder | triplet accuracy (Euclidean) | (cosine) | probe R² |", "|---|---|---|---|"]
    for name, r in results["triplets"].items():
        lines.append(f"| {name} | {r['probe_triplet_acc']:.3f} | {r['probe_triplet_acc_cos']:.3f} | {r['probe_r2']:.3f} |")
    if results.get("search"):
        lines += ["", "## Mining search (changes to SEARCH_BASE: batch_all, squared distances of normalised embeddings, margin 0.2, batch 32; one seed, 4,000 steps, online probe at the last step)", "",
                  "| setting | probe R² (step) | of ceiling | NN ratio | triplet acc. | (cosine) | collapsed | minutes |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, r in results["search"].items():
            if "note" in r:  # a run stopped by hand, with why
                lines.append(f"| {name} | {r['note']} | | | | | | |")
                continue
            last = r["last"]
            lines.append(f"| {name} | {last['probe_r2']:.3f} ({last['step']}) | {last.get('probe_r2_of_ceiling', float('nan')):.2f} | "
                         f"{last['probe_nn_ratio']:.3f} | {last['probe_triplet_acc']:.3f} | {last['probe_triplet_acc_cos']:.3f} | "
                         f"{bool(r['collapsed'])} | {r['seconds'] / 60:.1f} |")
    if results.get("levers"):
        lines += ["", "## Levers around the default vep (one change each to the study's vep, seed 0; its seed 0 first)", ""]
        reference = {"vep (the default)": {"0": results["study"]["vep"]["0"]}} if "0" in results.get("study", {}).get("vep", {}) else {}
        lines += study_table({**reference, **{name: {"0": run} for name, run in results["levers"].items()}})
    if results.get("sources"):
        lines += ["", "## Five source games (the paper's shooters), seed 0 (variant_<steps>steps)", ""]
        lines += study_table(results["sources"])
    for name, study in results.get("play", {}).items():
        lines += ["", f"## Better play: {name} (state ceiling {results['ceiling'][name]['r2']:.3f})", ""]
        lines += study_table(study)
    if results.get("study"):
        lines += ["", "## The study: mean ± 95% interval over pretraining seeds (online probe at the last step)", ""]
        lines += study_table(results["study"])
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/atari_diagnostics")
    parser.add_argument("--frames", type=int, default=300_000, help="random-play frames per game (the large dataset)")
    parser.add_argument("--small-frames", type=int, default=60_000, help="random-play frames per game (the small dataset)")
    parser.add_argument("--planner-frames", type=int, default=4_000, help="planner frames per game (the figures of docs/study_atari.md: 4k)")
    parser.add_argument("--steps", type=int, default=8000, help="pretraining steps per run")
    parser.add_argument("--probe-every", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--stages", nargs="*", default=["data", "ceiling", "vr", "triplets", "search", "study"],
                        help="data, ceiling, vr, triplets, search, levers, sources, play, study")
    parser.add_argument("--search-steps", type=int, default=4000, help="pretraining steps per setting of the mining search")
    parser.add_argument("--search", nargs="*", default=list(SEARCH), help="which settings of the search to run")
    parser.add_argument("--unseen-frames", type=int, default=20_000, help="random-play frames per unseen game")
    parser.add_argument("--levers", nargs="*", default=list(LEVERS), help="which levers of the stage levers to run")
    parser.add_argument("--sources-study", nargs="*", default=["vep", "vr", "tcn"],
                        help="which variants of STUDY the stage sources trains on the five shooters (seed 0)")
    parser.add_argument("--sources-steps", type=int, default=4000, help="pretraining steps per run of the stage sources")
    parser.add_argument("--play-behaviours", nargs="*", default=list(PLAY), choices=list(PLAY),
                        help="which behaviours the stage play collects and trains on, at --planner-frames per game")
    parser.add_argument("--play-study", nargs="*", default=["vep", "vr"],
                        help="which variants of STUDY the stage play trains on each behaviour's data")
    parser.add_argument("--play-seeds", nargs="*", type=int, default=[0], help="pretraining seeds of the stage play")
    parser.add_argument("--study", nargs="*", default=list(STUDY), help="which variants of the study to run")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2], help="pretraining seeds of the study")
    parser.add_argument("--study-steps", type=int, default=4000, help="pretraining steps per run of the study")
    add_executor_args(parser)
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    store = Results(out / "results.json")
    if args.stages:  # a run without stages only redraws the table and the plot of the recorded one
        store.data.update({"config": vars(args), "versions": package_versions()})
    datasets = {f"random_{args.frames // 1000}k": (RANDOM_PLAY, args.frames, 0),
                f"random_{args.small_frames // 1000}k": (RANDOM_PLAY, args.small_frames, 1),
                f"planner_{args.planner_frames // 1000}k": (PLANNER_PLAY, args.planner_frames, 2)}
    large, small = list(datasets)[:2]
    unseen = out / f"unseen_{args.unseen_frames // 1000}k"

    jobs = Jobs.from_args(args, out / "logs")

    def record(section: str, settings: dict | None = None):
        """``store.merge`` of a job's result under ``section`` by the name after the job's
        stage (``vr/<run>`` -> ``section[<run>]``), with its ``settings[name]`` where given."""
        def merge(job: str, run: dict) -> None:
            name = job.split("/", 1)[1]
            store.merge([section, name], {"settings": settings[name], **run} if settings else run)
        return merge

    if "data" in args.stages:
        for name, (policy, frames, seed) in datasets.items():
            store.merge(["data", name], collect(out / name, policy, frames, args.workers, seed))
        store.merge(["data", unseen.name], collect(unseen, RANDOM_PLAY, args.unseen_frames, args.workers, 3, UNSEEN))
    if "ceiling" in args.stages:
        for name in datasets:
            store.merge(["ceiling", name], ceiling(out / name))
        # random play at the planner data's size: the ceiling depends on the data's size too
        store.merge(["ceiling", f"{large}_at_{args.planner_frames // 1000}k"], ceiling(out / large, frames=args.planner_frames))
    if "vr" in args.stages:
        plan = {f"vr/vr_{name}_{aug['kind']}": (pretrain, {"dataset": out / name, "run": out / "runs" / f"vr_{name}_{aug['kind']}",
                                                           "method": "vr", "steps": args.steps, "probe_every": args.probe_every,
                                                           "augment": aug})
                for name in (small, large) for aug in ({"kind": "none"}, {"kind": "shift", "pad": 4})}
        jobs.run(plan, record("pretrain"), str(out / "runs"))
    if "triplets" in args.stages:
        store.merge(["triplets", "random"], random_encoder(out / large))
        encoders = {"vep_eq1": ("vep_eq1", {}), "vep_mined": ("vep", {"loss": SEARCH_BASE}), "tcn": ("tcn", {})}
        plan = {f"triplets/{name}_{large}_none": (pretrain, {"dataset": out / large, "run": out / "runs" / f"{name}_{large}_none",
                                                             "method": method, "steps": args.steps, "probe_every": args.probe_every,
                                                             "augment": {"kind": "none"}, **spec})
                for name, (method, spec) in encoders.items()}
        jobs.run(plan, record("pretrain"), str(out / "runs"))
        for name in (*encoders, "vr"):  # vr: the vr stage's run on the same data
            store.merge(["triplets", name], store.data["pretrain"][f"{name}_{large}_none"]["last"])
    if "search" in args.stages:
        plan = {}
        for name in args.search:
            spec = json.loads(json.dumps(SEARCH[name]))
            augment, steps = spec.pop("augment", {"kind": "none"}), spec.pop("steps", args.search_steps)
            spec["loss"] = {**SEARCH_BASE, **spec.get("loss", {})}
            plan[f"search/{name}"] = (pretrain, {"dataset": out / large, "run": out / "runs" / f"search_{name}", "method": "vep",
                                                 "steps": steps, "probe_every": steps // 2, "augment": augment, **spec})
        jobs.run(plan, record("search", SEARCH), str(out / "runs"))
    if "levers" in args.stages:
        plan = {}
        for name in args.levers:
            spec = json.loads(json.dumps(LEVERS[name]))
            batch, method = spec.pop("batch_size", STUDY_BATCH), spec.pop("method", "vep")
            steps = int(args.study_steps * spec.pop("steps_share", 1.0))
            plan[f"levers/{name}"] = (pretrain, {"dataset": out / large, "run": out / "runs" / f"levers_{name}", "method": method,
                                                 "steps": steps, "probe_every": steps // 2, "augment": {"kind": "none"},
                                                 "unseen": unseen, "batch_size": batch, **spec})
        jobs.run(plan, record("levers", LEVERS), str(out / "runs"))
    if "sources" in args.stages:
        five = out / f"sources5_{args.frames // 1000}k"
        if not (five / "data").exists():
            more = out / f"more_sources_{args.frames // 1000}k"
            store.merge(["data", more.name], collect(more, RANDOM_PLAY, args.frames, args.workers, 4, MORE_SOURCES))
            OfflineDataset.concat([OfflineDataset.load(out / large), OfflineDataset.load(more)], five).add_values(**VALUES)
        steps = args.sources_steps
        run_study(five, unseen, out / "runs" / f"sources5_{steps}steps", args.sources_study, [0], steps, args.probe_every,
                  lambda name, seed, run: store.merge(["sources", f"{name}_{steps}steps", str(seed)], run), jobs)
    if "play" in args.stages:
        for behaviour in args.play_behaviours:
            policy, seed = PLAY[behaviour]
            data = out / f"{behaviour}_{args.planner_frames // 1000}k"
            store.merge(["data", data.name], collect(data, policy, args.planner_frames, args.workers, seed))
            if data.name not in store.data.get("ceiling", {}):
                store.merge(["ceiling", data.name], ceiling(data))
            run_study(data, unseen, out / "runs" / "play" / data.name, args.play_study, args.play_seeds, args.study_steps, args.probe_every,
                      lambda name, seed, run, data=data: store.merge(["play", data.name, name, str(seed)], run), jobs)
    if "study" in args.stages:
        run_study(out / large, unseen, out / "runs", args.study, args.seeds, args.study_steps, args.probe_every,
                  lambda name, seed, run: store.merge(["study", name, str(seed)], run), jobs)
    results = store.data
    (out / "results.md").write_text(table(results))
    # one panel per stage with curves: the runs of the vr/triplets stages, the search, the
    # levers, the five sources and better play, the study (seed 0 of each variant, which every variant has)
    plot_curves({"data size, augmentation, objectives": results.get("pretrain", {}),
                 "mining search": {k: v for k, v in results.get("search", {}).items() if "curve" in v},
                 "levers around the default vep": results.get("levers", {}),
                 "five sources, better play (seed 0)": {**{f"sources5 {k}": v["0"] for k, v in results.get("sources", {}).items()},
                                                        **{f"{data} {k}": v["0"] for data, study in results.get("play", {}).items()
                                                           for k, v in study.items() if "0" in v}},
                 "study (seed 0)": {k: v["0"] for k, v in results.get("study", {}).items() if "curve" in v.get("0", {})}},
                out / "probe_curves.png")
    print(table(results))


if __name__ == "__main__":
    main()
