"""Ant-maze throughput: agent steps/s (1 agent step = 2 control steps = 50 physics steps), the
fast path against dm_control's composer environment on the same task.

Measured in this process on one thread, random actions, fixed start and goal, resets on
truncation (1200 steps):

- ``composer``: ``composer.Environment`` on :class:`AntMazeTask`, state only (its walker
  observables, no camera): the baseline;
- ``state``: :class:`AntMaze` without rendering (compiled once, ``mj_step`` directly);
- ``state 5ms``: the same at 5 ms physics (10 physics steps per agent step), the timing the
  state-based go-to-target policy (:class:`AntGoToEnv`) trains at;
- ``render``: the same plus the three 64x64 cameras every step, multisampling off;
- ``render msaa``: with 4x multisampling (dm_control's default);
- ``torchrl``: :class:`AntMazeEnv` with 4 envs and pixels, agent steps/s over all envs;
- ``2 procs``: two spawned processes, each running ``render``, started together: total
  agent steps/s (what two cores give).

Ratios are medians over rounds of per-round ratios; ``cpu/wall`` is this process's CPU time
over wall time in ``render`` (1.0: the GL rasteriser stays on one core).

    cd benchmarks && ../.venv/bin/python bench_ant_maze.py
    ../.venv/bin/python bench_ant_maze.py --maze medium7x7a --rounds 3 --json out.json
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import statistics
import time
from importlib.metadata import version

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np
import torch
from dm_control import composer

from _common import write_results
from vep_torchrl.data.schema import package_versions
from vep_torchrl.envs.ant_maze import MAZES, AntMaze, AntMazeEnv, build_task


def random_actions(steps: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (steps, 8))


def fast_rate(ant: AntMaze, steps: int, seed: int, render: bool) -> tuple[float, float]:
    """(agent steps/s, cpu/wall) of the fast path."""
    actions = random_actions(steps, seed)
    ant.reset()
    wall, cpu = time.perf_counter(), time.process_time()
    for a in actions:
        _, terminated, truncated = ant.step(a)
        if render:
            ant.pixels()
        if terminated or truncated:
            ant.reset()
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    return steps / wall, cpu / wall


def composer_rate(env: composer.Environment, repeat: int, steps: int, seed: int) -> float:
    actions = random_actions(steps, seed)
    env.reset()
    start = time.perf_counter()
    for a in actions:
        for _ in range(repeat):
            ts = env.step(a)
        if ts.last():
            env.reset()
    return steps / (time.perf_counter() - start)


def torchrl_rate(env: AntMazeEnv, steps: int, seed: int) -> float:
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.rand(env.num_envs, 8, generator=gen) * 2 - 1
        _, td = env.step_and_maybe_reset(td)
    return steps * env.num_envs / (time.perf_counter() - start)


def _worker(maze: str, steps: int, seed: int, barrier, queue) -> None:
    torch.set_num_threads(1)
    ant = AntMaze(maze, seed=seed)
    fast_rate(ant, 5, seed, render=True)  # GL and texture upload out of the clock
    barrier.wait()
    rate, _ = fast_rate(ant, steps, seed, render=True)
    queue.put((steps, steps / rate))
    ant.close()


def two_process_rate(maze: str, steps: int, seed: int, procs: int = 2) -> float:
    """Total agent steps/s of ``procs`` spawned processes rendering at once."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(procs), ctx.Queue()
    workers = [ctx.Process(target=_worker, args=(maze, steps, seed + i, barrier, queue)) for i in range(procs)]
    for w in workers:
        w.start()
    results = [queue.get() for _ in workers]
    for w in workers:
        w.join()
    return sum(n for n, _ in results) / max(t for _, t in results)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--maze", default="medium7x7a", choices=list(MAZES))
    parser.add_argument("--steps", type=int, default=500, help="agent steps per rendering setup and round "
                        "(state: 4x, composer: 2x, msaa: 1/2)")
    parser.add_argument("--envs", type=int, default=4, help="AntMazeEnv batch")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(1)  # per core

    ants = {"state": AntMaze(args.maze, seed=args.seed, render=False),
            "render": AntMaze(args.maze, seed=args.seed),
            "render msaa": AntMaze(args.maze, seed=args.seed, msaa=True),
            "state 5ms": AntMaze(args.maze, seed=args.seed, render=False, physics_dt=0.005)}
    task = build_task(args.maze, style=ants["state"].style, texture=ants["state"].texture)
    task.placement = ants["state"].fixed_placement
    env = composer.Environment(task, time_limit=ants["state"].max_steps * ants["state"].action_repeat * 0.025)
    tenv = AntMazeEnv(args.maze, args.envs, seed=args.seed)
    steps = {"composer": 2 * args.steps, "state": 4 * args.steps, "render": args.steps,
             "render msaa": max(1, args.steps // 2), "state 5ms": 8 * args.steps, "torchrl": max(1, args.steps // args.envs),
             "2 procs": args.steps}
    setups = tuple(steps)
    rows: dict[str, list[float]] = {k: [] for k in setups}
    cpu_per_wall = []
    for r in range(args.rounds):
        seed = args.seed + r
        rows["composer"].append(composer_rate(env, ants["state"].action_repeat, steps["composer"], seed))
        for key, ant in ants.items():
            rate, util = fast_rate(ant, steps[key], seed, render=key.startswith("render"))
            rows[key].append(rate)
            if key == "render":
                cpu_per_wall.append(util)
        rows["torchrl"].append(torchrl_rate(tenv, steps["torchrl"], seed))
        rows["2 procs"].append(two_process_rate(args.maze, steps["2 procs"], seed))
        print(f"round {r}: " + ", ".join(f"{k} {v[-1]:.0f}" for k, v in rows.items()), flush=True)
    env.close()
    tenv.close()

    def ratio(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(rows[a], rows[b], strict=True))

    med = {k: statistics.median(v) for k, v in rows.items()}
    ratios = {f"{k}/composer": ratio(k, "composer") for k in setups if k != "composer"}
    ratios.update({"render/state": ratio("render", "state"), "render msaa/render": ratio("render msaa", "render"),
                   "2 procs/render": ratio("2 procs", "render"), "state 5ms/state": ratio("state 5ms", "state")})
    print(f"\nagent steps/s ({args.maze}, median of {args.rounds} rounds; 1 agent step = 50 physics steps of 1 ms)")
    print(f"{'setup':<13} {'steps/s':>9} {'x composer':>11}")
    for k in setups:
        print(f"{k:<13} {med[k]:>9.0f} {med[k] / med['composer'] if k == 'composer' else ratios[f'{k}/composer']:>10.2f}x")
    print(f"render/state {ratios['render/state']:.2f}x, msaa/no msaa {ratios['render msaa/render']:.2f}x, "
          f"2 procs/1 proc {ratios['2 procs/render']:.2f}x, 5 ms/1 ms physics {ratios['state 5ms/state']:.2f}x, "
          f"render cpu/wall {statistics.median(cpu_per_wall):.2f}")
    write_results(args.json, {
        "config": vars(args),
        "steps_per_setup": steps,
        "steps_per_s": rows,
        "median_steps_per_s": med,
        "ratios": ratios,
        "render_cpu_per_wall": cpu_per_wall,
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "loadavg_1min_at_end": os.getloadavg()[0]},
        "versions": {**package_versions(), "mujoco": mujoco.__version__, "dm_control": version("dm-control")},
    })


if __name__ == "__main__":
    main()
