"""Success rate of the ant's waypoint follower at every kept checkpoint of its PPO run.

The follower (vep_torchrl.envs.ant_goto.FollowerDemonstrator) is the second ant-maze
behaviour family: a state-based go-to-target policy, trained with

    vep train env=antgoto:empty7x7 encoder=none checkpoint_every=100000 keep_checkpoints=12 \
        run_dir=runs/ant_goto

walking to the waypoints of the maze's shortest path. Early checkpoints reach fewer goals:
they are the "medium" policies of a data-quality study (collect with
``--policy "{kind: follower, run: runs/ant_goto, checkpoint: <frames>}"``). This script plays
--episodes random start/goal episodes (1 ms physics, the datasets' setting, no rendering) in
each maze with every checkpoint, and with the scripted trot for reference, then writes a
table, ``OUT/follower_checkpoints.json`` (with versions and settings) and
``OUT/follower_checkpoints.png``:

    python examples/studies/ant_follower_checkpoints.py runs/ant_goto --mazes empty7x7 medium7x7a
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from tqdm import tqdm

from vep_torchrl.collect.ant import GoToPolicy
from vep_torchrl.data.schema import package_versions, write_json_atomic
from vep_torchrl.envs.ant_success import success_rate
from vep_torchrl.runs import COMPLETE, complete_checkpoints


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.4))
    frames = [int(f) for f in results["follower"]]
    for maze in results["mazes"]:
        line, = ax.plot(frames, [results["follower"][str(f)][maze]["success"] for f in frames], "o-", label=f"follower, {maze}")
        ax.axhline(results["trot"][maze]["success"], color=line.get_color(), ls=":", label=f"trot, {maze}")
    ax.set_xlabel("PPO frames of the checkpoint (5 ms physics)")
    ax.set_ylabel(f"success over {results['episodes']} episodes")
    ax.set_ylim(-0.03, 1.03)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", help="a vep train env=antgoto:<maze> encoder=none run directory")
    parser.add_argument("--mazes", nargs="+", default=["empty7x7", "medium7x7a"])
    parser.add_argument("--episodes", type=int, default=30)
    parser.add_argument("--max-steps", type=int, default=1200)
    parser.add_argument("--seed", type=int, default=0, help="placements and dials (the same for every policy)")
    parser.add_argument("--checkpoints", type=int, nargs="*", default=None, help="frame counts to measure (default: every kept one)")
    parser.add_argument("--out", default=None, help="default: the run directory")
    args = parser.parse_args()

    frames = [int((p / COMPLETE).read_text()) for p in complete_checkpoints(args.run)]
    if not frames:
        raise SystemExit(f"{args.run} holds no complete checkpoint.")
    missing = sorted(set(args.checkpoints or []) - set(frames))
    if missing:
        raise SystemExit(f"{args.run} keeps no checkpoint at {missing} frames; it keeps {frames}.")
    frames = sorted(args.checkpoints) if args.checkpoints else frames
    common = dict(episodes=args.episodes, seed=args.seed, max_steps=args.max_steps)
    results = {"run": str(args.run), "mazes": args.mazes, "episodes": args.episodes, "max_steps": args.max_steps,
               "seed": args.seed, "trot": {}, "follower": {}, "versions": package_versions()}
    with tqdm(total=len(args.mazes) * (len(frames) + 1), desc="episodes", unit="maze") as bar:
        for maze in args.mazes:
            results["trot"][maze] = success_rate(maze, **common)
            bar.update()
        for f in frames:
            policy = GoToPolicy(args.run, checkpoint=f)
            results["follower"][str(f)] = {}
            for maze in args.mazes:
                results["follower"][str(f)][maze] = success_rate(maze, follower=policy, **common)
                bar.update()

    print(f"success (mean steps of the successful episodes) [share of moving steps facing the way it walks] over {args.episodes} episodes")
    print(f"{'policy':<18}" + "".join(f"{m:>27}" for m in args.mazes))
    rows = [("trot", results["trot"])] + [(f"follower @ {f}", results["follower"][str(f)]) for f in frames]
    for name, row in rows:
        print(f"{name:<18}" + "".join(f"{row[m]['success']:>12.2f} ({row[m]['mean_steps']:>5.0f}) [{row[m]['facing']:.2f}]" for m in args.mazes))
    out = Path(args.out or args.run)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "follower_checkpoints.json", json.loads(json.dumps(results)))
    plot(results, out / "follower_checkpoints.png")
    print(f"written to {out / 'follower_checkpoints.json'} and .png")


if __name__ == "__main__":
    main()
