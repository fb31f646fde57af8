"""Pretraining step throughput from a memory-mapped dataset, and peak memory against dataset size.

The targets of docs/design.md (Performance targets):

- the full step (sample from a memmap ``OfflineDataset``, gather the frames, encode, loss,
  update) runs at >= 85% of the same step on a batch already in memory;
- peak RSS of pretraining does not grow with the dataset (memmap). Reported as peak private
  (anonymous) memory, which is what a dataset read into RAM would inflate, beside peak RSS,
  which also counts the mapped dataset pages the run has touched.

Throughput is measured in this process, the two steps interleaved round by round. Peak
memory is measured in a fresh child process per dataset size (``VmHWM``), each running the
same number of full steps. Datasets are written once to ``--data-dir`` (kept for reruns).

    python benchmarks/bench_pretrain.py                              # 100k and 1M frames
    python benchmarks/bench_pretrain.py --sizes 20000 100000 --steps 30 --json out.json
"""

from __future__ import annotations

import argparse
import platform
import time
from pathlib import Path

import torch
from tqdm import tqdm

from _common import in_fresh_process, proc_status_mib, write_results
from vep_torchrl import OfflineDataset, OfflineDatasetWriter
from vep_torchrl.data.schema import package_versions
from vep_torchrl.models import ConvEncoder
from vep_torchrl.pretrain import get_method


def make_dataset(path: Path, frames: int, seed: int, block: int = 50_000) -> OfflineDataset:
    """Two tasks of random 1x84x84 frames, episodes of 500 frames, ~2% of frames rewarded."""
    if (path / "metadata.json").exists():
        ds = OfflineDataset.load(path)
        if len(ds) == frames and ds.has_values:
            return ds
    gen = torch.Generator().manual_seed(seed)
    with OfflineDatasetWriter(path, ["task_a", "task_b"], chunk_frames=block) as writer:
        for start in tqdm(range(0, frames, block), desc=f"writing {frames:,} frames", unit="block"):
            n = min(block, frames - start)
            done = torch.zeros(n, dtype=torch.bool)
            done[499::500] = True
            done[-1] = True
            writer.add_frames(
                torch.randint(0, 256, (n, 1, 84, 84), dtype=torch.uint8, generator=gen),
                (torch.rand(n, generator=gen) < 0.02).float(),
                done=done,
                task=int(start >= frames // 2),
            )
    ds = OfflineDataset.load(path)
    ds.add_values(gamma=0.95, reset_on_reward=True)
    return ds


def build(ds: OfflineDataset, batch_size: int, seed: int, method: str = "vep"):
    torch.manual_seed(seed)
    m = get_method(method)
    loss = m.make_loss(ConvEncoder(1, 84, 64))
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-4, betas=(0.5, 0.999))
    rb = ds.as_replay_buffer(m.make_sampler(), batch_size=batch_size, generator=torch.Generator().manual_seed(seed))
    return loss, optimizer, rb


def step(loss, optimizer, batch) -> None:
    out = loss(batch)
    total = torch.stack([v for k, v in out.items() if k.startswith("loss_")]).sum()
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    optimizer.step()


def throughput(ds: OfflineDataset, args) -> dict:
    loss, optimizer, rb = build(ds, args.batch_size, args.seed)
    in_memory = rb.sample().clone()  # a batch already in RAM: the same step without the data pipeline
    for _ in range(3):
        step(loss, optimizer, rb.sample())
        step(loss, optimizer, in_memory)
    best = {"full": 0.0, "in_memory": 0.0, "sample_only": 0.0}
    for _ in range(args.rounds):
        for name in best:
            t0 = time.perf_counter()
            for _ in range(args.steps):
                if name == "full":
                    step(loss, optimizer, rb.sample())
                elif name == "in_memory":
                    step(loss, optimizer, in_memory)
                else:
                    rb.sample()
            best[name] = max(best[name], args.steps / (time.perf_counter() - t0))
    return {
        "steps_per_s": best,
        "full_over_in_memory": best["full"] / best["in_memory"],
        "sample_share_of_full_step": best["full"] / best["sample_only"],
    }


def _peak_child(path: str, batch_size: int, steps: int, seed: int, queue) -> None:
    torch.set_num_threads(1)
    ds = OfflineDataset.load(path)
    loss, optimizer, rb = build(ds, batch_size, seed)
    peak_anon = 0.0
    for _ in range(steps):
        step(loss, optimizer, rb.sample())
        peak_anon = max(peak_anon, proc_status_mib("RssAnon")["RssAnon"])
    status = proc_status_mib("VmHWM", "RssAnon", "RssFile")
    queue.put({"peak_rss": status["VmHWM"], "peak_private": peak_anon, "mapped_file_pages": status["RssFile"]})


def peak_rss_mib(path: Path, args) -> dict[str, float]:
    return in_fresh_process(_peak_child, str(path), args.batch_size, args.rss_steps, args.seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[100_000, 1_000_000], help="dataset sizes (frames)")
    parser.add_argument("--data-dir", default="runs/bench_pretrain", help="where the datasets are written")
    parser.add_argument("--batch-size", type=int, default=32, help="triplets per step (3x frames)")
    parser.add_argument("--steps", type=int, default=40, help="steps per throughput round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--rss-steps", type=int, default=100, help="full steps in each peak-memory child")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args()

    datasets = {n: Path(args.data_dir) / f"frames_{n}" for n in args.sizes}
    for n, path in datasets.items():
        make_dataset(path, n, args.seed)
    results = {
        "config": vars(args),
        "versions": package_versions(),
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()},
        "throughput": throughput(OfflineDataset.load(datasets[max(args.sizes)]), args),
        "peak_rss_mib": {str(n): peak_rss_mib(path, args) for n, path in datasets.items()},
    }
    t = results["throughput"]
    rate = t["steps_per_s"]
    print(f"\nvep step, ConvEncoder 84x84, batch {args.batch_size} triplets ({3 * args.batch_size} frames), dataset of {max(args.sizes):,} frames")
    print(f"  full step (memmap sample + gather + encode + loss + update): {rate['full']:.2f} steps/s")
    print(f"  same step on a batch in memory:                             {rate['in_memory']:.2f} steps/s")
    print(f"  full / in memory: {t['full_over_in_memory']:.1%} (target >= 85%); rb.sample alone {rate['sample_only']:.1f}/s")
    print(f"memory over {args.rss_steps} full steps (fresh process per dataset), MiB:")
    print(f"  {'frames':>10} {'peak private':>13} {'peak RSS':>9} {'file pages mapped':>18}")
    for n, mem in results["peak_rss_mib"].items():
        print(f"  {int(n):>10,} {mem['peak_private']:13.1f} {mem['peak_rss']:9.1f} {mem['mapped_file_pages']:18.1f}")
    print("  (RSS also counts the dataset's page-cache pages mapped by the frames read: here the kernel")
    print("   maps ~1 MiB around each randomly read 7 KB frame, so it grows with the steps taken until")
    print("   the whole file is mapped; those pages are shared and reclaimable, not the run's memory)")
    write_results(args.json, results)


if __name__ == "__main__":
    main()
