"""Tune the ant maze demonstrator's trot (vep_torchrl.envs.ant_demonstrator.TrotParams).

Two stages, both seeded and deterministic:

1. speed: the five pattern parameters (frequency, hip, ankle, ankle_offset, lag) by random
   search, then coordinate search, on straight-line walks from rest in the middle of empty7x7
   (eight world directions, the ant facing 0.3 rad, --walk-steps agent steps each). Score: the
   slowest direction's speed plus a fifth of the mean speed, minus 3x the largest tilt above
   0.45 rad (a gait that rocks that much flips in the maze).
2. mazes: coordinate search from stage 1's best over the five and the shortcut ``clearance``,
   on the mean episode length (a failure counts as the step limit) of the full demonstrator
   over --episodes random episodes in each of empty7x7 and medium7x7a (placements of seed 1000,
   not those the tests and reports use).
3. reflex: the tilt threshold from a grid, on the same score over --reflex-episodes episodes in
   each of medium7x7a and medium7x7b (the ant flips in a few percent of the episodes, which
   stage 2's 20 episodes cannot resolve).

Candidates are rounded to 3 decimals before they are evaluated, so the printed best is exactly
what was measured; the defaults of TrotParams are this script's output with the default
arguments (391 CPU-s measured, 2 cores shared with another job):

    python examples/studies/tune_ant_trot.py
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from vep_torchrl.envs.ant_demonstrator import TrotParams, walk
from vep_torchrl.envs.ant_maze import AntMaze
from vep_torchrl.envs.ant_success import success_rate

PATTERN = ("frequency", "hip", "ankle", "ankle_offset", "lag")
#: stage 1's random-search box
BOX = {"frequency": (0.5, 3.0), "hip": (0.3, 3.0), "ankle": (0.1, 3.0), "ankle_offset": (-1.0, 1.0),
       "lag": (-np.pi, np.pi)}
#: first coordinate steps (halved after a round without improvement)
STEPS = {"frequency": 0.2, "hip": 0.25, "ankle": 0.25, "ankle_offset": 0.15, "lag": 0.3, "tilt": 0.1,
         "clearance": 0.15}
#: where stage 2 starts the reflex and steering constants (not TrotParams' defaults, which are this
#: script's output)
START = {"tilt": 0.5, "relax_steps": 4, "clearance": 0.7}
#: stage 3's tilt thresholds (radians; the tuned gait rocks up to ~0.4 in the open)
TILTS = (0.45, 0.5, 0.55, 0.6, 0.7)
LIMITS = {**BOX, "hip": (0.0, 4.0), "ankle": (0.0, 4.0), "frequency": (0.3, 6.0), "lag": (-2 * np.pi, 2 * np.pi),
          "tilt": (0.3, 1.5), "clearance": (0.3, 1.2)}


def rounded(params: TrotParams) -> TrotParams:
    return dataclasses.replace(params, **{k: round(float(getattr(params, k)), 3) for k in STEPS})


def speed_score(env: AntMaze, params: TrotParams, steps: int) -> tuple[float, np.ndarray, float]:
    speeds, tilt = [], 0.0
    for k in range(8):
        direction = 2 * np.pi * k / 8
        moved, t = walk(env, direction, steps, params=params, yaw=0.3)
        world = 0.3 + direction
        along = float(moved @ [np.cos(world), np.sin(world)])
        across = float(moved @ [-np.sin(world), np.cos(world)])
        speeds.append((along - abs(across)) / (steps * 0.05))
        tilt = max(tilt, t)
    v = np.array(speeds)
    return float(v.min() + 0.2 * v.mean() - 3.0 * max(0.0, tilt - 0.45)), v, tilt


def maze_score(params: TrotParams, episodes: int, mazes=("empty7x7", "medium7x7a")) -> tuple[float, dict]:
    out, lengths = {}, []
    for maze in mazes:
        r = success_rate(maze, episodes, seed=1000, params=params)
        out[maze] = r
        steps = r["mean_steps"] if r["success"] > 0 else 0.0
        lengths.append(r["success"] * steps + (1 - r["success"]) * 1200)
    return float(np.mean(lengths)), out


def coordinate_search(score, start: TrotParams, names, rounds: int, label: str, better: str):
    """Greedy +-step moves, one parameter at a time; steps halve after a round without progress."""
    sign = 1.0 if better == "higher" else -1.0
    best, (best_s, best_info) = start, score(start)
    steps = {k: STEPS[k] for k in names}
    print(f"[{label}] start {best_s:.3f} {best_info}", flush=True)
    for r in range(rounds):
        improved = False
        for name in names:
            for d in (+1, -1):
                lo, hi = LIMITS[name]
                value = float(np.clip(getattr(best, name) + d * steps[name], lo, hi))
                cand = rounded(dataclasses.replace(best, **{name: value}))
                if cand == best:
                    continue
                s, info = score(cand)
                if sign * s > sign * best_s:
                    best, best_s, best_info, improved = cand, s, info, True
                    print(f"[{label}] round {r} {name}={getattr(cand, name)}: {s:.3f} {info}", flush=True)
                    break
        if not improved:
            steps = {k: v / 2 for k, v in steps.items()}
    return best, best_s, best_info


def main(argv=None) -> TrotParams:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=40, help="stage 1 random-search samples")
    ap.add_argument("--walk-steps", type=int, default=80, help="agent steps per straight walk (0.05 s each)")
    ap.add_argument("--speed-rounds", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=10, help="stage 2 episodes per maze per candidate")
    ap.add_argument("--maze-rounds", type=int, default=1)
    ap.add_argument("--reflex-episodes", type=int, default=20, help="stage 3 episodes per maze per threshold")
    args = ap.parse_args(argv)
    t0 = time.process_time()
    rng = np.random.default_rng(args.seed)
    env = AntMaze("empty7x7", render=False)

    def speed(p):
        s, v, tilt = speed_score(env, p, args.walk_steps)
        return s, f"speeds {np.round(v, 2).tolist()} max tilt {tilt:.2f}"

    # stage 1a: random search
    best, best_s = None, -np.inf
    for i in range(args.samples):
        cand = rounded(TrotParams(**{k: float(rng.uniform(*BOX[k])) for k in PATTERN}, **START))
        s, info = speed(cand)
        if s > best_s:
            best, best_s = cand, s
            print(f"[speed random {i}] {s:.3f} {info} {[getattr(cand, k) for k in PATTERN]}", flush=True)
    # stage 1b: coordinate search on speed
    best, best_s, _ = coordinate_search(speed, best, PATTERN, args.speed_rounds, "speed", "higher")
    print(f"stage 1 ({time.process_time() - t0:.0f} CPU-s): {best}", flush=True)
    if args.maze_rounds == 0:
        return best

    # stage 2: coordinate search on the mazes' mean episode length
    def mazes(p):
        s, out = maze_score(p, args.episodes)
        return s, {m: (r["success"], round(r["mean_steps"], 1)) for m, r in out.items()}

    best, best_s, info = coordinate_search(mazes, best, (*PATTERN, "clearance"), args.maze_rounds, "mazes", "lower")
    print(f"stage 2 ({time.process_time() - t0:.0f} CPU-s): mean episode length {best_s:.1f}, {info}", flush=True)

    # stage 3: the reflex threshold on more episodes of the two mazes with the most flips
    scores = []
    for tilt in TILTS if args.reflex_episodes > 0 else ():
        cand = dataclasses.replace(best, tilt=tilt)
        s, out = maze_score(cand, args.reflex_episodes, ("medium7x7a", "medium7x7b"))
        scores.append((s, tilt))
        print(f"[reflex] tilt={tilt}: {s:.1f} {({m: (r['success'], round(r['mean_steps'], 1)) for m, r in out.items()})}",
              flush=True)
    if scores:
        best = dataclasses.replace(best, tilt=min(scores)[1])
    print(f"stage 3 ({time.process_time() - t0:.0f} CPU-s)")
    print(f"best: {best}")
    return best


if __name__ == "__main__":
    main()
