"""Which pretraining settings make VEP's embeddings carry value on real Atari frames?

(``--benchmark nav`` runs the same measures on the navigation split: sources Wall Street and
Union Square, unseen the other four cities, the authors' route demonstrations.)

The study behind docs/study_atari.md. Sources: the paper's five shooters; held out: episodes
of the sources from another collection seed, and the unseen Assault, BeamRider, Phoenix
and Riverraid. Every variant is pretrained with several seeds and measured on the held-out
frames by the diagnostics of `vep evaluate`:

- r2_src / r2_unseen: R² of a ridge value probe fit on the sources' held-out episodes,
  scored on other held-out source episodes and on the unseen games;
- nn_unseen: the cross-task nearest-neighbour value-error ratio among the unseen games
  (1: embeddings say nothing about value; lower is better);
- collapse: whether the Pretrainer's collapse monitor fired.

Each figure is measured under two value definitions: per reward segment (gamma 0.95,
`reset_on_reward`, the authors' Atari values) and whole episode (gamma 0.99, normalised
per task). Stages are skipped when their output exists, so the script can be rerun.

    python examples/studies/vep_atari_study.py --out runs/study_atari --behaviour agents
    python examples/studies/vep_atari_study.py --out runs/study_random --behaviour random --seeds 0
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch

from vep_torchrl.collect import collect_atari, collect_street_nav
from vep_torchrl.data import OfflineDataset
from vep_torchrl.diagnostics import cross_task_alignment, embed_frames, value_probe
from vep_torchrl.models import build_encoder, load_encoder
from vep_torchrl.pretrain import PretrainConfig, Pretrainer
from vep_torchrl.report import confidence_interval
from vep_torchrl.rl.train import TrainConfig, run_training

SOURCES = ["AirRaid", "Carnival", "DemonAttack", "NameThisGame", "SpaceInvaders"]
UNSEEN = ["Assault", "BeamRider", "Phoenix", "Riverraid"]
# --benchmark nav: the paper's navigation split, the authors' route demonstrations
NAV_SOURCES, NAV_UNSEEN = ["WallStreet", "UnionSquare"], ["HudsonRiver", "CMU", "Allegheny", "SouthShore"]
NAV_PLAY = {"kind": "route", "waypoints": 2, "length": [1, 400]}
RANDOM_PLAY = {"kind": "mixture", "components": [{"kind": "random"}, {"kind": "sticky", "repeat": 0.8}], "weights": [1, 1]}
# agents of two qualities (the final one and its half-way snapshot: checkpoints fall on whole
# 4096-frame batches, 31 and 62 of them), epsilon-greedy, and random play
AGENT_PLAY = {"kind": "mixture", "weights": [2, 1, 1], "components": [
    {"kind": "epsilon_greedy", "run": "{agents}/{task}", "epsilon": 0.05},
    {"kind": "epsilon_greedy", "run": "{agents}/{task}", "epsilon": 0.05, "checkpoint": 126_976},
    RANDOM_PLAY]}
AGENT_TRAINING = {"encoder": "random", "ppo": {"total_frames": 250_000}, "checkpoint_every": 125_000, "keep_checkpoints": 3,
                  "eval_episodes": 4}
VALUES = {"segment": {"gamma": 0.95, "reset_on_reward": True}, "episode": {"gamma": 0.99, "normalize": True}}

#: variant -> (value definition it trains on, PretrainConfig overrides); "random" is not trained
VARIANTS = {
    "random": ("segment", None),
    "vep_eq1": ("segment", {"method": "vep_eq1"}),
    "vep_l2": ("segment", {"method": "vep", "loss": {"distance": "cosine", "margin": 0.1}}),
    "vep_infonce": ("segment", {"method": "vep_infonce"}),
    "vep_temporal": ("segment", {"method": "vep_temporal"}),
    "vep_l2_vt0.05": ("segment", {"method": "vep", "loss": {"distance": "cosine", "margin": 0.1}, "sampler": {"v_thresh": 0.05}}),
    "vep_l2_episode": ("episode", {"method": "vep", "loss": {"distance": "cosine", "margin": 0.1}}),
    "vep_l2_stack4": ("segment", {"method": "vep", "loss": {"distance": "cosine", "margin": 0.1}, "frame_stack": 4}),
    "vep_default": ("segment", {"method": "vep"}),
    "tcn": ("segment", {"method": "tcn"}),
    "vr": ("segment", {"method": "vr"}),
    "vr_episode": ("episode", {"method": "vr"}),
}


def _resolve(policy, agents: Path):
    if isinstance(policy, dict):
        return {k: _resolve(v, agents) for k, v in policy.items()}
    if isinstance(policy, list):
        return [_resolve(v, agents) for v in policy]
    return policy.replace("{agents}", str(agents)) if isinstance(policy, str) else policy


def make_nav_data(out: Path, frames: int, heldout_frames: int) -> dict[str, Path]:
    """Route demonstrations in the two source cities, held-out ones (seed 1) there and in the
    four unseen cities."""
    paths = {"train": out / "data" / "train", "heldout": out / "data" / "heldout", "unseen": out / "data" / "unseen"}
    jobs = {"train": (NAV_SOURCES, frames, 0), "heldout": (NAV_SOURCES, heldout_frames, 1), "unseen": (NAV_UNSEEN, heldout_frames, 1)}
    for name, (cities, n, seed) in jobs.items():
        if not (paths[name] / "metadata.json").exists():
            shutil.rmtree(paths[name], ignore_errors=True)
            collect_street_nav(str(paths[name]), cities, n, policy=NAV_PLAY, workers=2, seed=seed)
    return paths


def make_data(out: Path, behaviour: str, frames: int, heldout_frames: int) -> dict[str, Path]:
    """Source data, held-out source episodes (seed 1) and unseen games (random play, seed 1)."""
    agents = out / "agents"
    policy = RANDOM_PLAY
    if behaviour == "agents":
        for game in SOURCES:
            run = agents / game
            if not (run / "metrics.json").exists():
                spec = {**TrainConfig().to_dict(), **AGENT_TRAINING, "env": f"atari:{game}", "run_dir": str(run)}
                run_training(TrainConfig.from_dict(spec))
        policy = _resolve(AGENT_PLAY, agents)
    paths = {"train": out / "data" / "train", "heldout": out / "data" / "heldout", "unseen": out / "data" / "unseen"}
    jobs = {"train": (SOURCES, frames, policy, 0), "heldout": (SOURCES, heldout_frames, policy, 1),
            "unseen": (UNSEEN, heldout_frames, RANDOM_PLAY, 1)}
    for name, (games, n, play, seed) in jobs.items():
        if not (paths[name] / "metadata.json").exists():
            shutil.rmtree(paths[name], ignore_errors=True)
            collect_atari(str(paths[name]), games, n, policy=play, num_envs=8, workers=2, seed=seed)
    return paths


def behaviour_returns(out: Path, frames: int) -> dict:
    """Episode returns of each component of the agent mixture and of uniform-random play,
    per source game (``frames`` frames each, seed 2): what the agents add to the data."""
    file = out / "behaviour.json"
    if file.exists():
        return json.loads(file.read_text())
    policies = {"uniform random": {"kind": "random"}, "random/sticky mixture": RANDOM_PLAY,
                "agent (final, eps 0.05)": AGENT_PLAY["components"][0], "agent (half-way, eps 0.05)": AGENT_PLAY["components"][1]}
    table = {}
    for label, policy in policies.items():
        path = out / "behaviour_data" / f"policy_{len(table)}"
        shutil.rmtree(path, ignore_errors=True)
        t0 = time.perf_counter()
        collect_atari(str(path), SOURCES, frames, policy=_resolve(policy, out / "agents"), num_envs=8, workers=2, seed=2)
        summary = OfflineDataset.load(path).summary()
        table[label] = {"frames_per_s": len(SOURCES) * frames / (time.perf_counter() - t0),
                        **{t["task"]: t["episode_return_quantiles"]["median"] for t in summary["tasks"]}}
        shutil.rmtree(path)
    file.write_text(json.dumps(table, indent=1))
    return table


def with_values(path: Path, name: str) -> OfflineDataset:
    """``path``'s frames with the ``name`` values: a folder beside it whose frames are hard
    links (frames are never rewritten), so each value definition costs no copy."""
    target = path.with_name(f"{path.name}_{name}")
    if not (target / "values").exists():
        shutil.rmtree(target, ignore_errors=True)
        shutil.copytree(path, target, copy_function=os.link, ignore=shutil.ignore_patterns("values"))
        OfflineDataset.load(target).add_values(**VALUES[name])
    return OfflineDataset.load(target)


def measure(encoder, heldout: dict[str, OfflineDataset], unseen: dict[str, OfflineDataset], frames_per_task: int) -> dict:
    out = {}
    a, b = (embed_frames(encoder, d, frames_per_task=frames_per_task) for d in (heldout["segment"], unseen["segment"]))
    n_src = int(a["task"].max()) + 1
    for name in VALUES:  # the same frames, valued both ways
        va = heldout[name].data["mc_value"]
        vb = unseen[name].data["mc_value"]
        ia, ib = a["index"], b["index"]
        z = torch.cat([a["z"], b["z"]])
        v = torch.cat([va[ia], vb[ib]]).float()
        t = torch.cat([a["task"], b["task"] + n_src])
        e = torch.cat([a["episode"], b["episode"] + int(a["episode"].max()) + 1])
        probe = value_probe(z, v, t, e, list(range(n_src)))
        unseen_mask = t >= n_src
        out[name] = {"r2_src": probe["r2_fit_tasks"], "r2_unseen": probe["r2_unseen_tasks"],
                     "nn_unseen": cross_task_alignment(z[unseen_mask], v[unseen_mask], t[unseen_mask])["mean_ratio"],
                     "nn_src": cross_task_alignment(z[~unseen_mask], v[~unseen_mask], t[~unseen_mask])["mean_ratio"]}
    return out


def summarise(results: dict, out: Path) -> dict:
    table = {}
    for variant in dict.fromkeys(k.split("/")[0] for k in results):
        runs = [r for k, r in results.items() if k.split("/")[0] == variant]
        row = {"seeds": len(runs), "collapsed": sum(bool(r.get("collapsed")) for r in runs),
               "pretrain_s": confidence_interval([r["seconds"] for r in runs])[0],
               "frames_per_s": confidence_interval([r.get("frames_per_s", float("nan")) for r in runs])[0]}
        for values in VALUES:
            for metric in ("r2_src", "r2_unseen", "nn_unseen", "nn_src"):
                row[f"{values}/{metric}"] = confidence_interval([r[values][metric] for r in runs])
        table[variant] = row
    lines = ["| variant | trained on | seeds | collapsed | " + " | ".join(
        f"{m} ({v})" for v in VALUES for m in ("R² src", "R² unseen", "NN ratio unseen")) + " | s / seed | frames/s |",
        "|" + "---|" * 12]
    for variant, row in table.items():
        cells = []
        for v in VALUES:
            for m in ("r2_src", "r2_unseen", "nn_unseen"):
                mean, half, _ = row[f"{v}/{m}"]
                cells.append(f"{mean:.3f}" + (f" ± {half:.3f}" if half == half else ""))
        lines.append(f"| {variant} | {VARIANTS[variant][0]} | {row['seeds']} | {row['collapsed']} | " + " | ".join(cells)
                     + f" | {row['pretrain_s']:.0f} | {row['frames_per_s']:.0f} |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
    (out / "summary.json").write_text(json.dumps(table, indent=1))
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.45 * len(table) + 1.5))
    names = list(table)
    for ax, metric in zip(axes, ("segment/nn_unseen", "segment/r2_unseen"), strict=True):
        means = [table[n][metric][0] for n in names]
        halves = [table[n][metric][1] if table[n][metric][1] == table[n][metric][1] else 0 for n in names]
        ax.barh(names, means, xerr=halves, color="tab:blue")
        ax.axvline(1.0 if "nn" in metric else 0.0, color="k", lw=0.8)
        ax.set_title(metric + " (95% CI over seeds)")
        ax.invert_yaxis()
    fig.tight_layout()
    fig.savefig(out / "study.png", dpi=110)
    print("\n".join(lines))
    return table


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="runs/study_atari")
    p.add_argument("--benchmark", choices=["atari", "nav"], default="atari", help="nav: the navigation split (route data)")
    p.add_argument("--behaviour", choices=["agents", "random"], default="agents", help="Atari: who plays the source games")
    p.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=8000, help="pretraining steps (value regression still rises at 8-10k on 300k frames)")
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--frames", type=int, default=300_000,
                   help="frames per source game (value becomes readable from 300k on; 40-60k overfit, docs/study_atari.md)")
    p.add_argument("--heldout-frames", type=int, default=6000, help="frames per game of the held-out data")
    p.add_argument("--frames-per-task", type=int, default=1000, help="frames per game the measures use")
    p.add_argument("--behaviour-frames", type=int, default=0, help="with agents: frames per game and policy to measure each behaviour's returns")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.benchmark == "nav":
        paths = make_nav_data(out, args.frames, args.heldout_frames)
    else:
        paths = make_data(out, args.behaviour, args.frames, args.heldout_frames)
    if args.benchmark == "atari" and args.behaviour == "agents" and args.behaviour_frames:
        for label, row in behaviour_returns(out, args.behaviour_frames).items():
            print(f"{label:<28} " + "  ".join(f"{g} {row[g]:.0f}" for g in SOURCES) + f"  ({row['frames_per_s']:.0f} frames/s)")
    train = {v: with_values(paths["train"], v) for v in VALUES}
    heldout = {v: with_values(paths["heldout"], v) for v in VALUES}
    unseen = {v: with_values(paths["unseen"], v) for v in VALUES}
    file = out / "results.json"
    results = json.loads(file.read_text()) if file.exists() else {}
    for variant in args.variants:
        values, overrides = VARIANTS[variant]
        for seed in args.seeds:
            key = f"{variant}/seed_{seed}"
            if key in results:
                continue
            t0 = time.perf_counter()
            record = {}
            if overrides is None:
                torch.manual_seed(seed)
                encoder = build_encoder({"class": "ConvEncoder", "embed_dim": 64}, train[values].frame_shape)
            else:
                run = out / "pretrain" / variant / f"seed_{seed}"
                shutil.rmtree(run, ignore_errors=True)
                spec = {**PretrainConfig().to_dict(), "dataset": str(train[values].path), "seed": seed, "steps": args.steps,
                        "batch_size": 32, "optimizer": {"name": "adam", "lr": args.lr, "betas": [0.5, 0.999]},
                        "run_dir": str(run), "checkpoint_every": args.steps, "log_every": 10, **overrides}
                summary = Pretrainer(PretrainConfig.from_dict(spec)).run()
                encoder = load_encoder(run / "encoder")
                frames_per_sample = {"vip": 4, "vr": 1, "vep_temporal": 6}.get(overrides["method"], 3)
                record = {"collapsed": summary["collapse"]["collapsed"], "collapse_step": summary["collapse"]["step"],
                          "final": summary["final"],
                          "frames_per_s": summary["steps_per_s"] * 32 * frames_per_sample * spec.get("frame_stack", 1)}
            record.update(measure(encoder, heldout, unseen, args.frames_per_task))
            record["seconds"] = time.perf_counter() - t0
            results[key] = record
            file.write_text(json.dumps(results, indent=1))
            print(key, json.dumps({v: {k: round(x, 3) for k, x in record[v].items()} for v in VALUES}),
                  "collapsed" if record.get("collapsed") else "", flush=True)
    summarise(results, out)


if __name__ == "__main__":
    main()
