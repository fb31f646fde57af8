"""The README's figure: what the frozen features read on the Atari sources, per method.

From the Atari study's recorded results (``docs/results/atari_diagnostics/results.json``,
section ``study``: three pretraining seeds per method at the shipped defaults, the online
probe every 1,000 steps): the held-out value probe R² over pretraining, mean and range over
the seeds, beside the random encoder's and the state ceiling (trees on the games' RAM).

    python examples/studies/readme_figure.py            # writes docs/img/atari_probe.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

LABELS = {"vep": "VEP (the default)", "vr": "value regression", "tcn": "TCN", "vep_eq1": "Eq. 1 as written"}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", type=Path, default=Path("docs/results/atari_diagnostics/results.json"),
                   help="the Atari study's results.json")
    p.add_argument("--out", type=Path, default=Path("docs/img/atari_probe.png"), help="the figure to write")
    args = p.parse_args()
    study = json.loads(args.results.read_text())["study"]
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for name, label in LABELS.items():
        curves = [[(c["step"], c["probe_r2"]) for c in run["curve"]] for run in study[name].values()]
        steps = [s for s, _ in curves[0]]
        r2 = np.array([[v for _, v in c] for c in curves])
        ax.plot(steps, r2.mean(0), marker="o", label=f"{label} ({len(curves)} seeds)")
        ax.fill_between(steps, r2.min(0), r2.max(0), alpha=0.2)
    ax.axhline(np.mean([r["last"]["probe_r2"] for r in study["random"].values()]), color="gray", ls="--",
               label="frozen random encoder")
    ax.axhline(np.mean([r["ceiling"]["r2"] for r in study["vep"].values()]), color="black", lw=0.8,
               label="state ceiling (trees on the RAM)")
    ax.set(xlabel="pretraining step (batch 64, Adam 1e-3)", ylabel="value probe R², held-out episodes",
           title="Atari sources: value read from the frozen features")
    ax.legend(fontsize=7.5, loc="upper left")
    fig.tight_layout()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=120)
    print(f"written to {args.out}")


if __name__ == "__main__":
    main()
