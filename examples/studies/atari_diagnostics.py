"""The diagnostics on real Atari frames: the state ceiling, data at scale, augmentation,
planner play, and the objective's held-out triplet accuracy (docs/study_atari.md, "What
the frames can tell").

Sources SpaceInvaders and DemonAttack, values per reward segment (gamma 0.95, the authors'
Atari values). Stages, each skipped when its output exists (so the script can be rerun
and extended):

1. data: random+sticky play at ``--frames`` and ``--small-frames`` per game, and planner
   play at ``--planner-frames`` per game, each recording ALE RAM as ``state``; frames/s
   and episode returns per behaviour;
2. ceiling: gradient-boosted trees on RAM (and the previous step's), fit on 80% of each
   dataset's episodes and scored on the other 20%;
3. vr: value regression with and without random-shift augmentation at both data sizes,
   the online probe every ``--probe-every`` steps (held-out probe R² and its fraction of
   the ceiling, on the same held-out frames);
4. triplets: the held-out triplet accuracy of vep, vep_mined, tcn, vr and a random encoder on the
   large dataset (the online probe's fixed held-out triplets).

Writes ``OUT/results.json``, ``OUT/results.md`` and ``OUT/probe_curves.png``.

    python examples/studies/atari_diagnostics.py --out runs/atari_diagnostics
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

GAMES = ["SpaceInvaders", "DemonAttack"]
RANDOM_PLAY = {"kind": "mixture", "components": [{"kind": "random"}, {"kind": "sticky", "repeat": 0.8}], "weights": [1, 1]}
PLANNER_PLAY = {"kind": "planner", "horizon": 12, "rollouts": 1, "epsilon": 0.0}
VALUES = {"gamma": 0.95, "reset_on_reward": True}
TRAIN = {"batch_size": 32, "optimizer": {"name": "adam", "lr": 1e-3}, "log_every": 100, "checkpoint_every": 2000,
         "on_collapse": "warn"}


def collect(path: Path, policy: dict, frames: int, workers: int, seed: int) -> dict:
    """A dataset of both games under ``policy`` with values; its frames/s and returns."""
    info = path.with_suffix(".json")
    if not (path / "data").exists():
        start = time.perf_counter()
        collect_atari(str(path), GAMES, frames, policy=policy, num_envs=2 * workers, workers=workers, seed=seed)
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


def pretrain(dataset: Path, run: Path, method: str, steps: int, probe_every: int, augment: dict) -> dict:
    """A pretraining run with the online probe; its probe curve, best and last figures."""
    if not (run / "summary.json").exists():
        config = PretrainConfig(dataset=str(dataset), method=method, run_dir=str(run), steps=steps, augment=augment,
                                probe={"every": probe_every, "held_out": 0.1, "frames_per_task": 2000}, **TRAIN)
        config.validate()
        Pretrainer(config).run()
    summary = json.loads((run / "summary.json").read_text())
    probe = summary["probe"]
    return {"seconds": summary["seconds"], "collapsed": summary["collapse"].get("collapsed"), "curve": probe["curve"],
            "best": probe["best"], "last": probe["last"], "ceiling": probe.get("state_ceiling")}


def random_encoder(dataset: Path) -> dict:
    """The online probe's figures for a frozen random encoder (the same held-out frames and triplets)."""
    ds = OfflineDataset.load(dataset)
    probe = OnlineProbe(ds, held_out=0.1, frames_per_task=2000, seed=0, v_thresh=0.1)
    torch.manual_seed(0)
    return probe(build_encoder({"class": "ConvEncoder", "embed_dim": 64}, ds.frame_shape, source="the dataset"))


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
    parser.add_argument("--stages", nargs="*", default=["data", "ceiling", "vr", "triplets"])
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

    def save() -> None:
        write_json_atomic(file, results)

    if "data" in args.stages:
        results["data"] = {name: collect(out / name, policy, frames, args.workers, seed)
                           for name, (policy, frames, seed) in datasets.items()}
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
        for method in ("vep", "vep_mined", "tcn"):
            run = f"{method}_{large}_none"
            results["pretrain"][run] = pretrain(out / large, out / "runs" / run, method, args.steps, args.probe_every, {"kind": "none"})
            results["triplets"][method] = results["pretrain"][run]["last"]
        results["triplets"]["vr"] = results["pretrain"][f"vr_{large}_none"]["last"]
        save()
    (out / "results.md").write_text(table(results))
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, r in results.get("pretrain", {}).items():
        ax.plot([p["step"] for p in r["curve"]], [p["probe_r2"] for p in r["curve"]], marker="o", label=name)
    ax.set_xlabel("pretraining step")
    ax.set_ylabel("held-out probe R²")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "probe_curves.png", dpi=110)
    print(table(results))


if __name__ == "__main__":
    main()
