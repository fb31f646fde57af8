"""The paper's navigation data-quality study (Sec. V, Fig. 7): VEP pretrained on six kinds
of suboptimal data, PPO in every city, one bar per dataset in each city.

Each dataset is one run of the experiment runner over examples/configs/nav_data_quality.yaml
(finished runs are skipped, interrupted ones resume), differing only in the data:

- length bands: episodes < 400, 500-800 and 1000-1400 steps, each with a return of 12-15;
- episodes completing 10% of the route;
- demonstrations from 3 and 4 cities.

    python examples/studies/nav_data_quality.py                       # the paper's budgets
    python examples/studies/nav_data_quality.py --set seeds=[0] train.ppo.total_frames=65536 \\
        collect.frames_per_task=20000 pretrain.steps=1000 run_dir=runs/nav_quality_small
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from vep_torchrl.experiment import ExperimentConfig, run_experiment

BASE = Path(__file__).resolve().parent.parent / "configs" / "nav_data_quality.yaml"

#: dataset name -> overrides of the base config (the paper's Fig. 7 bars)
DATASETS = {
    "length < 400": ["collect.policy.length=[1, 399]", "collect.policy.min_return=12"],
    "length 500-800": ["collect.policy.length=[500, 800]", "collect.policy.min_return=12"],
    "length 1000-1400": ["collect.policy.length=[1000, 1400]", "collect.policy.min_return=12"],
    "10% of the route": ["collect.policy.completion=0.1"],
    "3 cities": ["train_games=[WallStreet, UnionSquare, HudsonRiver]"],
    "4 cities": ["train_games=[WallStreet, UnionSquare, HudsonRiver, CMU]"],
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--set", nargs="*", default=[], help="overrides for every dataset's run (key=value)")
    parser.add_argument("--datasets", nargs="*", default=list(DATASETS), help="a subset of the datasets")
    args = parser.parse_args()

    base = ExperimentConfig.load(BASE, args.set)
    root = Path(base.run_dir)
    results = {}
    for k, name in enumerate(args.datasets):
        slug = name.replace(" ", "_").replace("%", "pct").replace("<", "lt")
        config = ExperimentConfig.load(BASE, [*args.set, *DATASETS[name], f"run_dir={root / slug}"])
        print(f"== dataset {k + 1}/{len(args.datasets)}: {name} -> {config.run_dir}")
        report = run_experiment(config)
        results[name] = {g: report["cells"][f"vep/{g}"] for g in report["games"] if f"vep/{g}" in report["cells"]}

    cities = list(dict.fromkeys(g for cells in results.values() for g in cells))
    fig, axes = plt.subplots(1, len(cities), figsize=(2.6 * len(cities), 3.4), sharey=True, squeeze=False)
    for ax, city in zip(axes[0], cities, strict=True):
        names = [n for n in results if city in results[n]]
        means = [results[n][city]["mean"] for n in names]
        # one seed has no interval: report.json writes null for it
        errors = [results[n][city]["ci95"] or 0.0 for n in names]
        ax.bar(range(len(names)), means, yerr=errors, color=[f"C{list(results).index(n)}" for n in names], capsize=3)
        ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=7)
        ax.set_title(city, fontsize=9)
    axes[0, 0].set_ylabel("final return, mean ± 95% CI")
    fig.tight_layout()
    root.mkdir(parents=True, exist_ok=True)
    fig.savefig(root / "data_quality.png", dpi=120)
    (root / "data_quality.json").write_text(json.dumps({"datasets": DATASETS, "overrides": args.set, "results": results}, indent=2))
    print(f"wrote {root / 'data_quality.png'} and {root / 'data_quality.json'}")


if __name__ == "__main__":
    main()
