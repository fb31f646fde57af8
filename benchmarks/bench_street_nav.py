"""City navigation throughput: agent steps/s per core, with and without rendering.

Issue target: >= 500 agent steps/s per core with 84x84 RGB views. Measured in this process
on one thread, random actions, per city:

- ``state``: the MDP alone (:class:`StreetNav` steps, no view): the baseline;
- ``render``: MDP + the view of every step, ray-cast (visible walls culled per node);
- ``all walls``: the same, casting every candidate wall (no culling), to show what the
  culling buys;
- ``cached``: MDP + views cropped from cached panoramas (``cache=`` every node);
- ``torchrl``: ``StreetNavEnv`` with 8 envs (TorchRL tensordicts, ``_reset`` masks),
  agent steps/s over all envs.

Nodes are visited once before the clock starts (the per-node culling and, for ``cached``,
the panoramas are built on first visit; their cost is reported as ``warm-up s``).
Ratios are medians over rounds of per-round ratios.

    python benchmarks/bench_street_nav.py                   # six cities, 2 rounds
    python benchmarks/bench_street_nav.py --cities CMU --rounds 3 --json out.json
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch
from tqdm import tqdm

from _common import write_results
from vep_torchrl.data.schema import package_versions
from vep_torchrl.envs.street_nav import CITY_STYLES, FacadeRenderer, StreetNav, StreetNavEnv, make_city


class AllWalls(FacadeRenderer):
    """The renderer without per-node culling: every in-range, facing wall is cast."""

    def _walls_near(self, node: int) -> np.ndarray:
        if node not in self._near:
            self._near[node] = self._candidates(node)
        return self._near[node]


def warm(nav: StreetNav) -> float:
    start = time.perf_counter()
    for node in range(len(nav.city)):
        nav.views.view(node, 0.0)
    return time.perf_counter() - start


def engine_rate(nav: StreetNav, steps: int, seed: int, render: bool) -> float:
    rng = np.random.default_rng(seed)
    actions = rng.integers(0, 5, steps)
    nav.reset(rng)
    start = time.perf_counter()
    for a in actions:
        _, terminated, truncated = nav.step(int(a))
        if render:
            nav.pixels()
        if terminated or truncated:
            nav.reset(rng)
    return steps / (time.perf_counter() - start)


def torchrl_rate(env: StreetNavEnv, steps: int, seed: int) -> float:
    env.set_seed(seed)
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        td["action"] = torch.randint(0, 5, (env.num_envs,), generator=gen)
        _, td = env.step_and_maybe_reset(td)
    return steps * env.num_envs / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cities", nargs="+", default=list(CITY_STYLES))
    parser.add_argument("--steps", type=int, default=1500, help="agent steps per setup and round")
    parser.add_argument("--envs", type=int, default=8, help="StreetNavEnv batch")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json")
    args = parser.parse_args()
    torch.set_num_threads(1)  # per core

    setups = ("state", "render", "all walls", "cached", "torchrl")
    results: dict[str, dict] = {}
    for name in tqdm(args.cities, desc="cities"):
        city = make_city(name)
        navs = {
            "state": StreetNav(city, FacadeRenderer(city)),
            "render": StreetNav(city, FacadeRenderer(city)),
            "all walls": StreetNav(city, AllWalls(city)),
            "cached": StreetNav(city, FacadeRenderer(city, cache=len(city))),
        }
        env = StreetNavEnv(city, args.envs, views=navs["render"].views)
        warmup = {k: warm(nav) for k, nav in navs.items() if k != "state"}
        rows: dict[str, list[float]] = {k: [] for k in setups}
        for r in range(args.rounds):
            for key, nav in navs.items():
                rows[key].append(engine_rate(nav, args.steps, args.seed + r, render=key != "state"))
            rows["torchrl"].append(torchrl_rate(env, max(1, args.steps // args.envs), args.seed + r))
        env.close()
        results[name] = {"steps_per_s": rows, "warmup_s": warmup, "nodes": len(city)}

    def ratio(rows: dict[str, list[float]], a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(rows[a], rows[b], strict=True))

    print(f"\nagent steps/s on one core, median of {args.rounds} rounds of {args.steps} random steps")
    print(f"{'city':<12} {'nodes':>6} {'state':>8} {'render':>8} {'all walls':>10} {'cached':>8} {'torchrl':>8}"
          f" {'render/500':>11} {'cull x':>7} {'torchrl/render':>15} {'warm-up s':>10}")
    for name, res in results.items():
        rows = res["steps_per_s"]
        med = {k: statistics.median(v) for k, v in rows.items()}
        res["ratios"] = {
            "render_vs_target": med["render"] / 500.0,
            "culling_speedup": ratio(rows, "render", "all walls"),
            "cached_vs_render": ratio(rows, "cached", "render"),
            "torchrl_vs_render": ratio(rows, "torchrl", "render"),
        }
        print(f"{name:<12} {res['nodes']:>6} " + " ".join(f"{med[k]:>{w}.0f}" for k, w in zip(setups, (8, 8, 10, 8, 8), strict=True))
              + f" {res['ratios']['render_vs_target']:>10.2f}x {res['ratios']['culling_speedup']:>6.1f}x"
              f" {res['ratios']['torchrl_vs_render']:>14.2f}x {res['warmup_s']['render']:>10.1f}")
    print("target: render >= 500 steps/s per core (render/500 >= 1)")
    write_results(args.json, {
        "config": vars(args),
        "cities": results,
        "target_steps_per_s": 500,
        "machine": {"platform": platform.platform(), "cpus": torch.get_num_threads()},
        "versions": package_versions(),
    })


if __name__ == "__main__":
    main()
