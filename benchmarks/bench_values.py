"""monte_carlo_values against TorchRL's reward2go on the same flat buffer (docs/design.md, Performance targets).

Prints, for both modes, the best-of-k time of each, the speed-up ratio (measured in this
process, alternating the two), the largest difference between their values, and the peak
extra memory of each (measured in a fresh child process, from ``VmHWM``).

    python benchmarks/bench_values.py                 # 10M frames
    python benchmarks/bench_values.py --frames 1000000 --repeats 5 --json out.json

Target: >= 10x faster than reward2go on 10M frames, identical values, both modes. The
reset-on-reward mode is compared with reward2go run on episodes cut at every reward, which
is what that mode computes.
"""

from __future__ import annotations

import argparse
import platform
import time

import torch
from torchrl.objectives.value.functional import reward2go

from _common import in_fresh_process, proc_status_mib, write_results
from vep_torchrl import monte_carlo_values
from vep_torchrl.data.schema import package_versions


def make_buffer(frames: int, seed: int, layout: str = "geometric") -> tuple[torch.Tensor, torch.Tensor]:
    """~2% of frames rewarded; episode ends either with probability 1/1000 per frame
    ("geometric": mean length 1000 with a long tail, the layout behind the ~14 s reward2go
    figure of docs/design.md) or every 500-3000 frames ("uniform": reward2go pads less here)."""
    gen = torch.Generator().manual_seed(seed)
    reward = (torch.rand(frames, 1, generator=gen) < 0.02).float()
    if layout == "geometric":
        done = torch.rand(frames, 1, generator=gen) < 1e-3
    elif layout == "uniform":
        lengths = torch.randint(500, 3000, (frames // 500 + 1,), generator=gen)
        ends = torch.cumsum(lengths, 0) - 1
        done = torch.zeros(frames, 1, dtype=torch.bool)
        done[ends[ends < frames], 0] = True
    else:
        raise ValueError(f"unknown layout {layout!r}; use 'geometric' or 'uniform'.")
    done[-1] = True
    return reward, done


def run(name: str, reward: torch.Tensor, done: torch.Tensor, reset: bool, gamma: float) -> torch.Tensor:
    if name == "ours":
        return monte_carlo_values(reward, done, gamma=gamma, reset_on_reward=reset)
    cut = done | (reward > 0) if reset else done
    return reward2go(reward, cut, gamma)


def _high_water_mib() -> float:
    return proc_status_mib("VmHWM")["VmHWM"]


def _peak_child(name, frames, seed, layout, reset, gamma, queue):
    reward, done = make_buffer(frames, seed, layout)
    small_done = done[:1000].clone()
    small_done[-1] = True
    run(name, reward[:1000], small_done, reset, gamma)  # warm-up: lazy initialisation
    base = _high_water_mib()
    run(name, reward, done, reset, gamma)
    queue.put(_high_water_mib() - base)


def peak_extra_mib(name, frames, seed, layout, reset, gamma) -> float:
    return in_fresh_process(_peak_child, name, frames, seed, layout, reset, gamma)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=10_000_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--gamma", type=float, default=0.95)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--layouts", nargs="+", default=["geometric", "uniform"], choices=["geometric", "uniform"])
    parser.add_argument("--no-memory", action="store_true", help="skip the child-process memory runs")
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args()

    print(f"{args.frames:,} frames, gamma {args.gamma}, torch threads {torch.get_num_threads()}")
    rows = []
    for layout in args.layouts:
        reward, done = make_buffer(args.frames, args.seed, layout)
        lengths = torch.diff(torch.cat([torch.tensor([-1]), done.squeeze(-1).nonzero().squeeze(-1)]))
        print(f"layout {layout}: {int(done.sum()):,} episodes (longest {int(lengths.max()):,} frames), "
              f"{int((reward > 0).sum()):,} rewarded frames")
        for reset in (False, True):
            best = {"ours": float("inf"), "reward2go": float("inf")}
            out = {}
            for _ in range(args.repeats):
                for name in best:  # alternate so that machine noise hits both alike
                    t0 = time.perf_counter()
                    out[name] = run(name, reward, done, reset, args.gamma)
                    best[name] = min(best[name], time.perf_counter() - t0)
            diff = (out["ours"] - out["reward2go"]).abs()
            big = out["reward2go"].abs() >= 1e-3
            row = {
                "layout": layout,
                "mode": "reset_on_reward" if reset else "episode",
                "ours_s": best["ours"],
                "reward2go_s": best["reward2go"],
                "speedup": best["reward2go"] / best["ours"],
                "max_abs_diff": float(diff.max()),
                "max_rel_diff_where_ge_1e-3": float((diff[big] / out["reward2go"][big].abs()).max()),
            }
            if not args.no_memory:
                for name in best:
                    row[f"{name}_peak_extra_mib"] = peak_extra_mib(name, args.frames, args.seed, layout, reset, args.gamma)
            rows.append(row)
            del out, diff

    print(f"\n{'layout':<10} {'mode':<16} {'ours s':>8} {'r2go s':>8} {'speed-up':>9} {'max |diff|':>11} {'max rel':>9}"
          + ("" if args.no_memory else f" {'ours MiB':>9} {'r2go MiB':>9}"))
    for r in rows:
        line = (f"{r['layout']:<10} {r['mode']:<16} {r['ours_s']:>8.3f} {r['reward2go_s']:>8.3f} {r['speedup']:>8.1f}x "
                f"{r['max_abs_diff']:>11.2e} {r['max_rel_diff_where_ge_1e-3']:>9.1e}")
        if not args.no_memory:
            line += f" {r['ours_peak_extra_mib']:>9.0f} {r['reward2go_peak_extra_mib']:>9.0f}"
        print(line)
    write_results(args.json, {"benchmark": "bench_values", "config": vars(args), "rows": rows,
                              "versions": package_versions(), "machine": platform.platform()})


if __name__ == "__main__":
    main()
