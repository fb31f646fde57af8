"""PPO's settings for the transfer study, chosen on the baselines only (docs/study_transfer.md).

The transfer study compares encoders by the reward PPO earns through them, so PPO's own
settings (learning rate, epochs, batch, entropy, gamma) must be ones at which PPO learns
within the budget, and they must not be tuned on the method under test. This script trains
PPO through the two baselines that need no pretraining, a frozen random encoder (``random``)
and the same architecture trained end to end (``e2e``), on an in-distribution game, under
each setting of ``SETTINGS``; the study then fixes the setting at which both learn and stand
furthest apart, for every method.

Every run is ``vep train`` (``RUN = OUT/<setting>/<encoder>/<game>/seed_<s>``): a finished run
is skipped and an interrupted one resumes, so the script can be stopped, rerun and run in
several processes side by side (``--settings``, ``--encoders`` pick their share). Writes
``OUT/results.json`` (one record per run: ``auc``, the mean training-episode return;
``final_return``, the mean of the last 10% of training episodes; ``curve``; the evaluation;
agent steps/s) and ``OUT/curves.png``.

    python examples/studies/ppo_search.py --out runs/ppo_search --settings cleanrl --encoders random
    python examples/studies/ppo_search.py --out runs/ppo_search --settings         # table and plot only
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from vep_torchrl.data.schema import package_versions, write_json_atomic
from vep_torchrl.report import learning_figures
from vep_torchrl.rl.train import TrainConfig, run_training

#: the candidate settings, over PPOConfig's defaults (the authors' RLlib values scaled to a
#: CPU: lr 1e-4, gamma 0.95, 10 epochs of 4096 frames in minibatches of 512, entropy 0.01,
#: clip 0.1); every one trains on minibatches of 64-step sequences (ppo.sequence_length),
#: which makes the end-to-end updates ~3.5x cheaper (benchmarks/bench_e2e.py)
SETTINGS: dict[str, dict] = {
    "authors": {"sequence_length": 64},
    # CleanRL's PPO for Atari: 8 envs x 128 steps, 4 epochs of 4 minibatches, Adam 2.5e-4, gamma 0.99
    "cleanrl": {"lr": 2.5e-4, "gamma": 0.99, "epochs": 4, "frames_per_batch": 1024, "minibatch": 256, "sequence_length": 64},
    # the same at the learning rate at which the frozen heads began to learn (issue's first look)
    "cleanrl_lr1e-3": {"lr": 1e-3, "gamma": 0.99, "epochs": 4, "frames_per_batch": 1024, "minibatch": 256,
                       "sequence_length": 64},
}
# each with the frozen embedding stack standardised (ppo.embedding_norm: the statistics of 4,096
# random-action steps); an end-to-end run ignores it, so e2e runs only under these names
SETTINGS.update({f"{name}_norm": {**spec, "embedding_norm": 4096} for name, spec in list(SETTINGS.items())})
# and with a lost life ending the training episode (the Atari env's episodic_life, DeepMind's
# EpisodicLifeEnv: what CleanRL, RLlib's Atari wrappers and TorchRL's PPO example train with)
SETTINGS.update({f"{name}_life": {**SETTINGS[name], "env_kwargs": {"episodic_life": True}}
                 for name in ("cleanrl_norm", "cleanrl_lr1e-3_norm")})
# and with two hidden layers of 256 in each head (ppo.hidden) instead of one linear layer: RLlib's
# default model for a vector observation, which the authors' PPO on frozen embeddings would get
SETTINGS.update({f"{name}_mlp": {**SETTINGS[name], "hidden": 256} for name in ("cleanrl_norm_life", "cleanrl_lr1e-3_norm_life")})
#: what every run shares: one worker thread, no collector processes (two runs share the 2 cores)
COMMON = {"threads": 1, "eval_episodes": 8, "checkpoint_every": 50_000, "logger": "csv"}


def run(out: Path, setting: str, encoder: str, game: str, seed: int, steps: int) -> dict:
    """One PPO run (resumed or skipped where it exists); its figures."""
    folder = out / setting / encoder / game / f"seed_{seed}"
    if not (folder / "metrics.json").exists():
        ppo = dict(SETTINGS[setting])
        env_kwargs = ppo.pop("env_kwargs", {})
        config = TrainConfig.from_dict({
            **COMMON, "env": f"atari:{game}", "encoder": encoder, "seed": seed, "run_dir": str(folder),
            "env_kwargs": env_kwargs, "ppo": {**ppo, "total_frames": steps, "collector_workers": 0},
        })
        run_training(config, resume=(folder / "config.json").exists())
    metrics = json.loads((folder / "metrics.json").read_text())
    figures = learning_figures(metrics["episode_returns"], metrics["frames"])
    evaluation = metrics.get("evaluation") or {}
    return {**figures, "setting": setting, "encoder": encoder, "game": game, "seed": seed,
            "evaluation": evaluation.get("mean_return"), "agent_steps_per_s": metrics["frames"] / metrics["seconds"]}


def table(runs: dict[str, dict]) -> str:
    lines = ["| setting | encoder | game | seed | agent steps | episodes | auc | final return | evaluation | steps/s |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs.values():
        lines.append(f"| {r['setting']} | {r['encoder']} | {r['game']} | {r['seed']} | {r['agent_steps']:,} | {r['episodes']} | "
                     f"{r['auc']:.0f} | {r['final_return']:.0f} | {r['evaluation'] or float('nan'):.0f} | "
                     f"{r['agent_steps_per_s']:.0f} |")
    return "\n".join(lines)


def plot(runs: dict[str, dict], file: Path) -> None:
    settings = sorted({r["setting"] for r in runs.values()})
    fig, axes = plt.subplots(1, len(settings), figsize=(4.5 * len(settings), 3.4), squeeze=False, sharey=True)
    for ax, setting in zip(axes[0], settings, strict=True):
        for r in (r for r in runs.values() if r["setting"] == setting):
            steps, returns = zip(*r["curve"], strict=True)
            ax.plot(steps, returns, label=f"{r['encoder']} {r['game']} s{r['seed']}")
        ax.set(title=setting, xlabel="agent steps", ylabel="training-episode return")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(file, dpi=110)
    plt.close(fig)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/ppo_search"), help="the search's folder")
    p.add_argument("--settings", nargs="*", default=list(SETTINGS), choices=list(SETTINGS), help="settings to run")
    p.add_argument("--encoders", nargs="*", default=["random", "e2e"], choices=["random", "e2e"], help="baselines to run")
    p.add_argument("--games", nargs="*", default=["SpaceInvaders"], help="in-distribution games to run on")
    p.add_argument("--seeds", nargs="*", type=int, default=[0], help="PPO seeds")
    p.add_argument("--steps", type=int, default=250_000, help="agent steps per run (4 emulator frames each)")
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results_file = args.out / "results.json"
    for setting in args.settings:
        for encoder in args.encoders:
            for game in args.games:
                for seed in args.seeds:
                    record = run(args.out, setting, encoder, game, seed, args.steps)
                    # merged into the file as it is now: other processes may have added runs
                    data = json.loads(results_file.read_text()) if results_file.exists() else {}
                    data.setdefault("runs", {})[f"{setting}/{encoder}/{game}/seed_{seed}"] = record
                    data.update({"settings": SETTINGS, "common": COMMON, "versions": package_versions()})
                    write_json_atomic(results_file, data)
    data = json.loads(results_file.read_text()) if results_file.exists() else {"runs": {}}
    if data["runs"]:
        print(table(data["runs"]))
        plot(data["runs"], args.out / "curves.png")


if __name__ == "__main__":
    main()
