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
   augmentation), each a change to ``SEARCH_BASE``, ``--search-steps`` steps, one seed;
6. study: every variant of ``STUDY`` (the default vep, vep_eq1, the authors' temporal
   variant, TCN plain and mined, value regression, a random encoder...) for each of
   ``--seeds``, with the online probe on held-out source episodes and on the unseen games
   (a probe fit on their own episodes, and their state ceiling).

Writes ``OUT/results.json``, ``OUT/results.md`` and ``OUT/probe_curves.png``.

    python examples/studies/atari_diagnostics.py --out runs/atari_diagnostics
    python examples/studies/atari_diagnostics.py --stages data search study
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from vep_torchrl.collect import collect_atari
from vep_torchrl.data import OfflineDataset
from vep_torchrl.data.schema import package_versions, write_json_atomic
from vep_torchrl.data.validation import episode_returns
from vep_torchrl.diagnostics import split_episodes, state_ceiling
from vep_torchrl.models import build_encoder
from vep_torchrl.pretrain import PretrainConfig, Pretrainer
from vep_torchrl.pretrain.probe import OnlineProbe
from vep_torchrl.report import confidence_interval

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
#: the study (stage "study"): variant -> PretrainConfig overrides ("random": the untrained encoder);
#: mined variants of the baselines mine as the default vep does, each by its own criterion
STUDY = {
    "random": None,
    "vep": {"method": "vep"},
    "vep_eq1": {"method": "vep_eq1"},
    "vep_l2": {"method": "vep_eq1", "loss": {"distance": "cosine", "margin": 0.1}},
    "vep_infonce": {"method": "vep_infonce"},
    "vep_temporal": {"method": "vep_temporal"},
    "vep_temporal_mined": {"method": "vep_temporal", "loss": {"match": "value", "v_thresh": 0.1}},
    "tcn": {"method": "tcn"},
    "tcn_mined": {"method": "tcn", "loss": {"mining": "batch_all", "mine_by": "time", "d_thresh": 2, "distance": "euclidean",
                                            "normalize": True, "margin": 0.2}},
    "vr": {"method": "vr"},
    "vep_shift": {"method": "vep", "augment": {"kind": "shift", "pad": 4}},
}
#: every variant of the study trains on batches of 64 (the search's best batch size), for
#: --study-steps steps: as many samples as 8000 steps of 32
STUDY_BATCH = 64
TRAIN = {"batch_size": 32, "optimizer": {"name": "adam", "lr": 1e-3}, "log_every": 100, "checkpoint_every": 2000,
         "on_collapse": "warn"}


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


def ceiling(path: Path, seed: int = 0, frames: int | None = None) -> dict:
    """Trees on RAM, fit on 80% of the episodes, R² on the other 20% (whole episodes);
    ``frames``: only the first whole episodes of each task, in a seeded order, up to that
    many frames per task (to compare datasets of different sizes at one size)."""
    data = OfflineDataset.load(path).data
    valued = data["mc_value"] > 0
    if frames is not None:
        keep = torch.zeros_like(valued)
        gen = torch.Generator().manual_seed(seed)
        for t in torch.unique(data["task"]).tolist():
            ids = torch.unique(data["episode"][data["task"] == t])
            lengths = torch.bincount(data["episode"], minlength=int(data["episode"].max()) + 1)[ids]
            order = torch.randperm(len(ids), generator=gen)
            taken = order[: int((lengths[order].cumsum(0) < frames).sum()) + 1]
            keep |= torch.isin(data["episode"], ids[taken])
        valued &= keep
    valued = valued.nonzero().squeeze(1)
    held = split_episodes(data["episode"][valued], data["task"][valued], torch.Generator().manual_seed(seed), 0.2)
    out = state_ceiling(data, valued[~held], valued[held], max_fit=200_000, seed=seed)
    return {k: v for k, v in out.items() if k != "model"}


def pretrain(dataset: Path, run: Path, method: str, steps: int, probe_every: int, augment: dict,
             unseen: Path | None = None, **overrides) -> dict:
    """A pretraining run with the online probe (on ``unseen`` games too, where given); its
    probe curve, best and last figures (``overrides``: further PretrainConfig fields, over
    the study's TRAIN settings)."""
    if not (run / "summary.json").exists():
        probe = {"every": probe_every, "held_out": 0.1, "frames_per_task": 2000, "unseen": str(unseen or "")}
        config = PretrainConfig(dataset=str(dataset), method=method, run_dir=str(run), steps=steps, augment=augment,
                                probe=probe, **{**TRAIN, **overrides})
        config.validate()
        Pretrainer(config).run()
    summary = json.loads((run / "summary.json").read_text())
    probe = summary["probe"]
    return {"seconds": summary["seconds"], "collapsed": summary["collapse"].get("collapsed"), "curve": probe["curve"],
            "best": probe["best"], "last": probe["last"], "ceiling": probe.get("state_ceiling")}


def random_encoder(dataset: Path, unseen: Path | None = None, seed: int = 0) -> dict:
    """The online probe's figures for a frozen random encoder (the same held-out frames and triplets)."""
    ds = OfflineDataset.load(dataset)
    probe = OnlineProbe(ds, held_out=0.1, frames_per_task=2000, seed=0, v_thresh=0.1,
                        unseen=OfflineDataset.load(unseen) if unseen else None)
    torch.manual_seed(seed)
    return probe(build_encoder({"class": "ConvEncoder", "embed_dim": 64}, ds.frame_shape, source="the dataset"))


STUDY_FIGURES = {"probe_r2": "R² held-out sources", "probe_r2_of_ceiling": "of ceiling",
                 "probe_r2_unseen_own": "R² unseen (own probe)", "probe_r2_unseen_own_of_ceiling": "of unseen ceiling",
                 "probe_r2_unseen": "R² unseen (source probe)", "probe_nn_ratio_unseen": "NN ratio unseen",
                 "probe_triplet_acc": "triplet acc.", "probe_triplet_acc_cos": "(cosine)"}


def study_table(study: dict) -> list[str]:
    """Mean ± 95% interval over seeds of each variant's last probe figures."""
    lines = ["| variant | seeds | collapsed | " + " | ".join(STUDY_FIGURES.values()) + " | minutes |",
             "|---" * (len(STUDY_FIGURES) + 4) + "|"]
    for name, seeds in study.items():
        runs = list(seeds.values())
        cells = []
        for key in STUDY_FIGURES:
            mean, half, _ = confidence_interval([r["last"].get(key, float("nan")) for r in runs])
            cells.append(f"{mean:.3f}" + (f" ± {half:.3f}" if half == half else ""))
        collapsed = sum(bool(r.get("collapsed")) for r in runs)
        minutes = confidence_interval([r.get("seconds", float("nan")) / 60 for r in runs])[0]
        lines.append(f"| {name} | {len(runs)} | {collapsed} | " + " | ".join(cells) + f" | {minutes:.1f} |")
    return lines


def table(results: dict) -> str:
    lines = ["## Behaviour: frames/s and episode returns", "",
             "| data | frames | frames/s | SpaceInvaders return (mean, median) | DemonAttack return (mean, median) |",
             "|---|---|---|---|---|"]
    for name, d in results["data"].items():
        r = d["returns"]
        lines.append(f"| {name} | {d['frames']} | {d['frames_per_s']:.0f} | "
                     + " | ".join(f"{r[g]['mean']:.0f}, {r[g]['median']:.0f} ({r[g]['episodes']} ep.)" for g in GAMES) + " |")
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
    if results.get("study"):
        lines += ["", "## The study: mean ± 95% interval over pretraining seeds (online probe at the last step)", ""]
        lines += study_table(results["study"])
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default="runs/atari_diagnostics")
    parser.add_argument("--frames", type=int, default=300_000, help="random-play frames per game (the large dataset)")
    parser.add_argument("--small-frames", type=int, default=60_000, help="random-play frames per game (the small dataset)")
    parser.add_argument("--planner-frames", type=int, default=10_000, help="planner frames per game")
    parser.add_argument("--steps", type=int, default=8000, help="pretraining steps per run")
    parser.add_argument("--probe-every", type=int, default=1000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--stages", nargs="*", default=["data", "ceiling", "vr", "triplets", "search", "study"],
                        help="data, ceiling, vr, triplets, search, study")
    parser.add_argument("--search-steps", type=int, default=4000, help="pretraining steps per setting of the mining search")
    parser.add_argument("--search", nargs="*", default=list(SEARCH), help="which settings of the search to run")
    parser.add_argument("--unseen-frames", type=int, default=20_000, help="random-play frames per unseen game")
    parser.add_argument("--study", nargs="*", default=list(STUDY), help="which variants of the study to run")
    parser.add_argument("--seeds", nargs="*", type=int, default=[0, 1, 2], help="pretraining seeds of the study")
    parser.add_argument("--study-steps", type=int, default=4000, help="pretraining steps per run of the study")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    file = out / "results.json"
    results = json.loads(file.read_text()) if file.exists() else {}
    if args.stages:  # a run without stages only redraws the table and the plot of the recorded one
        results.update({"config": vars(args), "versions": package_versions()})
    datasets = {f"random_{args.frames // 1000}k": (RANDOM_PLAY, args.frames, 0),
                f"random_{args.small_frames // 1000}k": (RANDOM_PLAY, args.small_frames, 1),
                f"planner_{args.planner_frames // 1000}k": (PLANNER_PLAY, args.planner_frames, 2)}
    large, small = list(datasets)[:2]
    unseen = out / f"unseen_{args.unseen_frames // 1000}k"

    def save() -> None:
        write_json_atomic(file, results)

    def merge_and_save(section: list[str], value: dict) -> None:
        """Record ``value`` at ``results[section[0]][section[1]]...`` in the file as it is
        now: several processes may run parts of one stage side by side."""
        nonlocal results
        results = {**json.loads(file.read_text()), **({"config": results["config"]} if "config" in results else {})}
        node = results
        for key in section[:-1]:
            node = node.setdefault(key, {})
        node[section[-1]] = value
        save()

    if "data" in args.stages:
        results["data"] = {name: collect(out / name, policy, frames, args.workers, seed)
                           for name, (policy, frames, seed) in datasets.items()}
        results["data"][unseen.name] = collect(unseen, RANDOM_PLAY, args.unseen_frames, args.workers, 3, UNSEEN)
        save()
    if "ceiling" in args.stages:
        results["ceiling"] = {name: ceiling(out / name) for name in datasets}
        # random play at the planner data's size: the ceiling depends on the data's size too
        results["ceiling"][f"{large}_at_{args.planner_frames // 1000}k"] = ceiling(out / large, frames=args.planner_frames)
        save()
    if "vr" in args.stages:
        results.setdefault("pretrain", {})
        for name in (small, large):
            for aug in ({"kind": "none"}, {"kind": "shift", "pad": 4}):
                run = f"vr_{name}_{aug['kind']}"
                results["pretrain"][run] = pretrain(out / name, out / "runs" / run, "vr", args.steps, args.probe_every, aug)
                save()
    if "triplets" in args.stages:
        results["triplets"] = {"random": random_encoder(out / large)}
        for name, (method, spec) in {"vep_eq1": ("vep_eq1", {}), "vep_mined": ("vep", {"loss": SEARCH_BASE}), "tcn": ("tcn", {})}.items():
            run = f"{name}_{large}_none"
            results["pretrain"][run] = pretrain(out / large, out / "runs" / run, method, args.steps, args.probe_every, {"kind": "none"}, **spec)
            results["triplets"][name] = results["pretrain"][run]["last"]
        results["triplets"]["vr"] = results["pretrain"][f"vr_{large}_none"]["last"]
        save()
    if "search" in args.stages:
        for name in args.search:
            spec = json.loads(json.dumps(SEARCH[name]))
            augment, steps = spec.pop("augment", {"kind": "none"}), spec.pop("steps", args.search_steps)
            spec["loss"] = {**SEARCH_BASE, **spec.get("loss", {})}
            run = pretrain(out / large, out / "runs" / f"search_{name}", "vep", steps, steps // 2, augment, **spec)
            merge_and_save(["search", name], {"settings": SEARCH[name], **run})
    if "study" in args.stages:
        for seed in args.seeds:
            for name in args.study:
                if STUDY[name] is None:
                    run = {"last": random_encoder(out / large, unseen, seed), "seconds": 0.0, "collapsed": False}
                else:
                    spec = json.loads(json.dumps(STUDY[name]))
                    method, augment = spec.pop("method"), spec.pop("augment", {"kind": "none"})
                    run = pretrain(out / large, out / "runs" / f"study_{name}_seed{seed}", method, args.study_steps,
                                   args.probe_every, augment, unseen, seed=seed, batch_size=STUDY_BATCH, **spec)
                merge_and_save(["study", name, str(seed)], run)
    (out / "results.md").write_text(table(results))
    # one panel per stage with curves: the runs of the vr/triplets stages, the search, the
    # study (seed 0 of each variant, which every variant has)
    panels = {"data size, augmentation, objectives": results.get("pretrain", {}),
              "mining search": {k: v for k, v in results.get("search", {}).items() if "curve" in v},
              "study (seed 0)": {k: v["0"] for k, v in results.get("study", {}).items() if "curve" in v.get("0", {})}}
    fig, axes = plt.subplots(1, 3, figsize=(18, 4.5), sharey=True)
    for ax, (title, runs) in zip(axes, panels.items(), strict=True):
        for name, r in runs.items():
            ax.plot([p["step"] for p in r["curve"]], [p["probe_r2"] for p in r["curve"]], marker="o", label=name)
        ax.set_title(title)
        ax.set_xlabel("pretraining step")
        ax.legend(fontsize=7)
    axes[0].set_ylabel("held-out probe R²")
    fig.tight_layout()
    fig.savefig(out / "probe_curves.png", dpi=110)
    print(table(results))


if __name__ == "__main__":
    main()
