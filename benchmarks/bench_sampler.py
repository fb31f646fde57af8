"""ValueTripletSampler throughput against per-sample and plain-searchsorted samplers (docs/design.md, Performance targets).

Index-only: B = 256 triplets per call over 5 tasks x 2M frames, for three value layouts:
"reset" (values gamma**k up to the next reward, the authors' setting: few distinct values),
"episode" (whole-episode discounted returns normalised per task: millions of distinct
values) and "mixed" (tasks 0-2 "reset", tasks 3-4 "episode"). Three samplers draw the same
triplets (paper Algorithm 1) in this process, with their calls interleaved so machine noise
hits all alike:

- ours: ``ValueTripletSampler.sample``, with ``draw_ahead=8`` (the default) and ``1``;
- bisect: a per-sample Python sampler of the kind the authors wrote (sorted value lists
  per task, ``bisect`` and ``random`` for every triplet);
- searchsorted: a plain vectorised torch version (``torch.searchsorted`` over all frames).

Then full ``rb.sample()`` throughput from a memory-mapped ``OfflineDataset`` with 84x84
pixels (smaller, ``--pixel-frames``), with and without ``prefetch``, and the share of that
time the sampler takes.

    python benchmarks/bench_sampler.py
    python benchmarks/bench_sampler.py --frames 200000 --json out.json   # a quick run

Targets: >= 1M triplets/s index-only and >= 20x the bisect sampler, on every layout
(``ours``, the default ``draw_ahead=8``; ``"meets_target"`` in the JSON).
"""

from __future__ import annotations

import argparse
import bisect
import platform
import random
import tempfile
import time

import torch
from tensordict import TensorDict
from torchrl.data import TensorStorage

from _common import write_results
from vep_torchrl import OfflineDataset, ValueTripletSampler, monte_carlo_values, normalize_per_task
from vep_torchrl.data.schema import package_versions


def make_rewards(frames: int, tasks: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """~2% of frames rewarded, episodes end with probability 1/1000 per frame."""
    gen = torch.Generator().manual_seed(seed)
    n = frames * tasks
    reward = (torch.rand(n, generator=gen) < 0.02).float()
    done = torch.rand(n, generator=gen) < 1e-3
    done[frames - 1 :: frames] = True  # episodes do not cross tasks
    return reward, done, torch.arange(tasks).repeat_interleave(frames)


LAYOUTS = ("reset", "episode", "mixed")
TARGET_RATE, TARGET_RATIO = 1e6, 20.0


def make_values(frames: int, tasks: int, layout: str, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    reward, done, task = make_rewards(frames, tasks, seed)
    if layout in ("reset", "mixed"):
        reset = monte_carlo_values(reward, done, gamma=0.95, reset_on_reward=True)
    if layout in ("episode", "mixed"):
        episode = normalize_per_task(monte_carlo_values(reward, done, gamma=0.95), task)
    if layout == "reset":
        return reset, task
    if layout == "episode":
        return episode, task
    return torch.where(task < 3, reset, episode), task


class BisectSampler:
    """Per-sample triplets with ``bisect`` on sorted Python lists, as the authors' code did."""

    def __init__(self, value: torch.Tensor, task: torch.Tensor, v_thresh: float, seed: int):
        self.v = v_thresh
        self.rng = random.Random(seed)
        self.values, self.rows = [], []
        for t in range(int(task.max()) + 1):
            rows = ((task == t) & (value > 0)).nonzero().squeeze(-1)
            order = torch.argsort(value[rows], stable=True)
            self.values.append(value[rows][order].tolist())
            self.rows.append(rows[order].tolist())

    def sample(self, batch_size: int) -> list[tuple[int, int, int]]:
        out, rng, v, n = [], self.rng, self.v, len(self.values)
        while len(out) < batch_size:
            g = 1.0 - rng.random()
            i, j, k = rng.randrange(n), rng.randrange(n), rng.randrange(n)
            vi, vj, vk = self.values[i], self.values[j], self.values[k]
            a0, a1 = bisect.bisect_left(vi, g - v), bisect.bisect_right(vi, g + v)
            p0, p1 = bisect.bisect_left(vj, g - v), bisect.bisect_right(vj, g + v)
            n0, n1 = bisect.bisect_left(vk, g - v), bisect.bisect_right(vk, g + v)
            outside = n0 + len(vk) - n1
            if a1 <= a0 or p1 <= p0 or outside == 0:
                continue  # redraw g
            m = rng.randrange(outside)
            out.append((self.rows[i][rng.randrange(a0, a1)], self.rows[j][rng.randrange(p0, p1)], self.rows[k][m if m < n0 else n1 + m - n0]))
        return out


class SearchsortedSampler:
    """Vectorised torch triplets: ``torch.searchsorted`` over all frames' sorted keys."""

    def __init__(self, value: torch.Tensor, task: torch.Tensor, v_thresh: float, seed: int):
        keep = (value > 0).nonzero().squeeze(-1)
        keys = (task[keep] << 32) | value[keep].view(torch.int32).long()
        self.keys, order = torch.sort(keys)
        self.rows = keep[order]
        self.num_tasks = int(task.max()) + 1
        self.first = torch.searchsorted(self.keys, torch.arange(self.num_tasks + 1) << 32)
        self.v = v_thresh
        self.gen = torch.Generator().manual_seed(seed)

    def _key(self, task, x):
        return (task << 32) | x.float().clamp_min(0).view(torch.int32).long()

    def sample(self, batch_size: int) -> torch.Tensor:
        u = torch.rand(7, batch_size, dtype=torch.float64, generator=self.gen)
        g = 1.0 - u[0]
        tasks = (u[1:4] * self.num_tasks).long().clamp_max(self.num_tasks - 1)
        start = torch.searchsorted(self.keys, self._key(tasks, g - self.v))
        stop = torch.searchsorted(self.keys, self._key(tasks, g + self.v), side="right")
        first, last = self.first[tasks], self.first[tasks + 1]
        inside = stop - start
        below = start - first
        total = torch.where(torch.arange(3)[:, None] < 2, inside, below + last - stop)
        k = torch.minimum((u[4:] * total).long(), (total - 1).clamp_min(0))
        pos = torch.where(torch.arange(3)[:, None] < 2, start + k, torch.where(k < below, first + k, stop + k - below))
        return self.rows[pos.clamp(0, self.rows.numel() - 1)].T  # no redraws: an upper bound on its speed


def interleaved_rates(samplers: dict, batch_size: int, calls: int, rounds: int) -> dict[str, float]:
    """Best triplets/s of each sampler over ``rounds`` rounds of ``calls`` calls, interleaved."""
    best = dict.fromkeys(samplers, 0.0)
    for _ in range(rounds):
        for name, (fn, n_calls) in samplers.items():
            n = max(1, int(calls * n_calls))
            t0 = time.perf_counter()
            for _ in range(n):
                fn(batch_size)
            best[name] = max(best[name], n * batch_size / (time.perf_counter() - t0))
    return best


def index_only(args, layout: str) -> dict:
    value, task = make_values(args.frames, args.tasks, layout, args.seed)
    storage = TensorStorage(TensorDict({"mc_value": value, "task": task}, [value.numel()]))
    ours = ValueTripletSampler(v_thresh=args.v_thresh, draw_ahead=1)
    ours._rng = torch.Generator().manual_seed(args.seed)
    ahead = ValueTripletSampler(v_thresh=args.v_thresh, draw_ahead=8)  # the default
    ahead._rng = torch.Generator().manual_seed(args.seed)
    t0 = time.perf_counter()
    ix = ours.index_for(storage)
    build_s = time.perf_counter() - t0
    bis = BisectSampler(value, task, args.v_thresh, args.seed)
    plain = SearchsortedSampler(value, task, args.v_thresh, args.seed)
    rates = interleaved_rates(
        {
            "ours_draw_ahead_1": (lambda b: ours.sample(storage, b), 1.0),
            "ours_draw_ahead_8": (lambda b: ahead.sample(storage, b), 1.0),
            "bisect": (bis.sample, 0.05),  # ~20x slower: fewer calls for a similar wall time
            "searchsorted": (plain.sample, 0.3),
        },
        args.batch_size,
        args.calls,
        args.rounds,
    )
    return {
        "layout": layout,
        "valued_frames": len(ix.values),
        "distinct_values": int(ix.values.num_distinct.sum()),
        "index_build_s": build_s,
        "index_mib": ix.values.nbytes / 2**20,
        "triplets_per_s": rates,
        "ratio_vs_bisect": rates["ours_draw_ahead_8"] / rates["bisect"],
        "ratio_vs_bisect_draw_ahead_1": rates["ours_draw_ahead_1"] / rates["bisect"],
        "ratio_vs_searchsorted": rates["ours_draw_ahead_8"] / rates["searchsorted"],
        "redraw_share": ours.stats["redraws"] / max(ours.stats["samples"], 1),  # draw_ahead=1: per served triplet
        "meets_target": rates["ours_draw_ahead_8"] >= TARGET_RATE and rates["ours_draw_ahead_8"] / rates["bisect"] >= TARGET_RATIO,
    }


def full_sample(args) -> dict:
    """``rb.sample()`` from a memory-mapped dataset: index draw plus the [B, 3] pixel gather."""
    reward, done, task = make_rewards(args.pixel_frames, args.tasks, args.seed)
    n = reward.numel()
    pixels = torch.randint(0, 256, (n, 1, 84, 84), dtype=torch.uint8, generator=torch.Generator().manual_seed(args.seed))
    with tempfile.TemporaryDirectory() as tmp:
        names = [f"task_{t}" for t in range(args.tasks)]
        OfflineDataset.from_arrays(pixels, reward, done=done, task=task, tasks=names, path=f"{tmp}/ds")
        del pixels
        ds = OfflineDataset.load(f"{tmp}/ds")
        ds.add_values(gamma=0.95, reset_on_reward=True)
        out = {"frames": n, "frame_shape": [1, 84, 84], "batch_size": args.batch_size}
        for prefetch in (None, 4):
            sampler = ValueTripletSampler(v_thresh=args.v_thresh, draw_ahead=1)  # its share per batch
            rb = ds.as_replay_buffer(sampler, batch_size=args.batch_size, generator=torch.Generator().manual_seed(0), prefetch=prefetch)
            rb.sample()  # builds the index, warms the page cache
            for _ in range(5):
                rb.sample()
            t0 = time.perf_counter()
            for _ in range(args.full_calls):
                rb.sample()
            per_batch = (time.perf_counter() - t0) / args.full_calls
            t0 = time.perf_counter()
            for _ in range(args.full_calls):
                sampler.sample(rb.storage, args.batch_size)
            index_s = (time.perf_counter() - t0) / args.full_calls
            out[f"prefetch_{prefetch}"] = {
                "batches_per_s": 1 / per_batch,
                "triplets_per_s": args.batch_size / per_batch,
                "sampler_share": index_s / per_batch,
            }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=2_000_000, help="frames per task (index-only)")
    parser.add_argument("--tasks", type=int, default=5)
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--v-thresh", type=float, default=0.1)
    parser.add_argument("--calls", type=int, default=400, help="sampler calls per round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--pixel-frames", type=int, default=20_000, help="frames per task with pixels")
    parser.add_argument("--full-calls", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--layouts", nargs="+", choices=LAYOUTS, default=list(LAYOUTS))
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args()
    torch.set_num_threads(1)  # a data-loading thread, beside a training process

    results = {
        "config": vars(args),
        "versions": package_versions(),
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()},
        "targets": {"triplets_per_s": TARGET_RATE, "ratio_vs_bisect": TARGET_RATIO},
        "index_only": [index_only(args, layout) for layout in args.layouts],
        "full_sample": full_sample(args),
    }
    print(f"\nindex-only, B={args.batch_size}, {args.tasks} tasks x {args.frames:,} frames, v_thresh={args.v_thresh}")
    print("M/s = million triplets per second; ours = draw_ahead 8 (the default), ahead1 = draw_ahead 1")
    print(
        f"{'layout':8} {'distinct':>10} {'ours M/s':>9} {'ahead1 M/s':>11} {'bisect M/s':>11} {'ss M/s':>8} "
        f"{'x bisect':>9} {'ahead1 x':>9} {'x ss':>6} {'redraws':>8}"
    )
    for r in results["index_only"]:
        rate = r["triplets_per_s"]
        print(
            f"{r['layout']:8} {r['distinct_values']:>10,} {rate['ours_draw_ahead_8'] / 1e6:9.2f} "
            f"{rate['ours_draw_ahead_1'] / 1e6:11.2f} {rate['bisect'] / 1e6:11.3f} {rate['searchsorted'] / 1e6:8.2f} "
            f"{r['ratio_vs_bisect']:9.1f} {r['ratio_vs_bisect_draw_ahead_1']:9.1f} {r['ratio_vs_searchsorted']:6.1f} "
            f"{r['redraw_share']:8.2%}"
        )
    met = all(r["meets_target"] for r in results["index_only"])
    print(f"target >= {TARGET_RATE / 1e6:g}M triplets/s and >= {TARGET_RATIO:g}x bisect on every layout: {'met' if met else 'NOT met'}")
    full = results["full_sample"]
    print(f"\nrb.sample() from memmap, {full['frames']:,} frames of 1x84x84, B={args.batch_size} triplets")
    for key in ("prefetch_None", "prefetch_4"):
        r = full[key]
        print(f"  {key:14} {r['batches_per_s']:8.1f} batches/s  {r['triplets_per_s'] / 1e3:8.1f}k triplets/s  sampler {r['sampler_share']:.1%} of the time")
    write_results(args.json, results)


if __name__ == "__main__":
    main()
