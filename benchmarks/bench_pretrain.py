"""Pretraining step throughput from a memory-mapped dataset, and how it scales with the dataset.

The targets of docs/design.md (Performance targets):

- the full step (sample from a memmap ``OfflineDataset``, gather the frames, encode, loss,
  update) runs at >= 85% of the same step on a batch already in memory;
- throughput and peak memory of pretraining do not depend on the dataset's size: the
  whole dataset is never in the run's memory.

Two measurements:

``throughput``: at the largest size, the full step against the same step on a batch in
memory, interleaved round by round in this process.

``scale``: the same pretraining pipeline as ``vep pretrain`` (the method's sampler, wrapped
by a ``SubsetSampler`` over the online probe's training episodes when the probe is on, the
dataset's replay buffer, the loss and Adam), on each dataset size, with the probe off and
on, for ``vep`` (``[B, 3]`` triplets) and ``vr`` (``[B]`` frames). Each run is a fresh
process (its own peak RSS, ``VmHWM``), started after the dataset's page-cache pages are
dropped (``POSIX_FADV_DONTNEED``), and times three passes of ``--scale-steps`` steps
(``--uncached-steps`` for the last):

- ``cold``: first touch of the frames, read from the disk;
- ``warm``: the same batches again (the sampler's draws replayed), every frame cached;
- ``uncached``: the pixel file's pages dropped before every step (not timed): each
  frame is read from the disk, the steady state of a dataset larger than the page cache.

Per pass: steps/s, frames/s, the split (index draw, pixel gather from the memmap, the rest
of ``rb.sample``, forward/backward/update) and the disk bytes read per step; per run: the
probe's set-up, one probe measurement (cold, then warm) and its cost per step at
``--probe-every``, peak RSS, peak private memory and the dataset pages left mapped. Sizes
and gathers alternate within each round (``--scale-rounds``; the best round is kept) so
that drifting machine load hits all alike; ratios are against the smallest size.

``--gathers mmap read`` also runs the pipeline with a plain ``TensorStorage`` (the pixels
gathered through the memory map, as before ``DatasetStorage``), the baseline of the fix.

Datasets are written once to ``--data-dir`` (two tasks of random 1x84x84 frames, episodes
of 500-2000 frames, ~1% of frames rewarded, values ``gamma=0.95, reset_on_reward``; the
pipeline's speed does not depend on what the frames show) and kept for reruns.

    python benchmarks/bench_pretrain.py                                   # 40k and 600k frames
    python benchmarks/bench_pretrain.py --sizes 40000 600000 1500000 --gathers mmap read --json out.json
"""

from __future__ import annotations

import argparse
import ctypes
import mmap
import platform
import time
from collections import defaultdict
from pathlib import Path

import torch
from torchrl.data import ImmutableDatasetWriter, TensorDictReplayBuffer, TensorStorage
from tqdm import tqdm

from _common import evict_page_cache, in_fresh_process, io_counters, proc_status_mib, write_results
from vep_torchrl import OfflineDataset, OfflineDatasetWriter
from vep_torchrl.data.schema import PIXELS, package_versions
from vep_torchrl.models import ConvEncoder
from vep_torchrl.pretrain import get_method
from vep_torchrl.pretrain.probe import OnlineProbe
from vep_torchrl.samplers.subset import SubsetSampler

FRAMES_PER_SAMPLE = {"vep": 3, "vr": 1}  # frames gathered per batch element


def make_dataset(path: Path, frames: int, seed: int, block: int = 50_000) -> OfflineDataset:
    """Two tasks (half the frames each) of random 1x84x84 frames, episodes of 500-2000
    frames, ~1% of frames rewarded, with values (gamma 0.95, reset_on_reward)."""
    if (path / "metadata.json").exists():
        ds = OfflineDataset.load(path)
        if len(ds) == frames and ds.has_values:
            return ds
    gen = torch.Generator().manual_seed(seed)
    with OfflineDatasetWriter(path, ["task_a", "task_b"], chunk_frames=block) as writer:
        bar = tqdm(total=frames, desc=f"writing {frames:,} frames", unit="frame", unit_scale=True)
        for task, count in enumerate((frames // 2, frames - frames // 2)):
            while count > 0:
                n = min(block, count)
                lengths = torch.randint(500, 2001, (n // 500 + 1,), generator=gen).cumsum(0)
                ends = torch.cat([lengths[lengths < n], torch.tensor([n])]) - 1
                done = torch.zeros(n, dtype=torch.bool)
                done[ends] = True
                writer.add_frames(
                    torch.randint(0, 256, (n, 1, 84, 84), dtype=torch.uint8, generator=gen),
                    (torch.rand(n, generator=gen) < 0.01).float(),
                    done=done,
                    task=task,
                )
                count -= n
                bar.update(n)
        bar.close()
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


# -- scale ----------------------------------------------------------------------------------
def _timed(obj, name: str, into: dict, key: str) -> None:
    """Accumulate the seconds spent in ``obj.name`` under ``into[key]``."""
    f = getattr(obj, name)

    def wrapper(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            into[key] += time.perf_counter() - t

    setattr(obj, name, wrapper)


def _drop_pixels(ds: OfflineDataset) -> None:
    """Drop the pixel file's pages from the page cache, and from this process's map of it
    (``MADV_DONTNEED`` on the copy-on-write map, never written: its pages are the file's),
    so that the next reads come from the disk."""
    pixels = ds.data.get(PIXELS)
    libc = ctypes.CDLL(None, use_errno=True)
    libc.madvise.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
    start = pixels.data_ptr() // mmap.PAGESIZE * mmap.PAGESIZE
    libc.madvise(start, pixels.data_ptr() + pixels.numel() * pixels.element_size() - start, 4)  # MADV_DONTNEED
    evict_page_cache(pixels.filename)


def _scale_child(path: str, method: str, probe_on: bool, gather: str, cfg: dict, queue) -> None:
    torch.set_num_threads(cfg["threads"])
    evict_page_cache(path)  # the first pass reads from the disk
    anon_start = proc_status_mib("RssAnon")["RssAnon"]
    t0 = time.perf_counter()
    ds = OfflineDataset.load(path)
    torch.manual_seed(cfg["seed"])
    m = get_method(method)
    loss = m.make_loss(ConvEncoder(1, 84, 64))
    optimizer = torch.optim.Adam(loss.parameters(), lr=1e-4, betas=(0.5, 0.999))
    sampler, probe = m.make_sampler(), None
    setup = {"load_s": time.perf_counter() - t0}
    if probe_on:  # as the Pretrainer builds it
        t = time.perf_counter()
        probe = OnlineProbe(ds)
        sampler = SubsetSampler(sampler, probe.train_rows)
        setup["probe_init_s"] = time.perf_counter() - t
    storage = ds.as_storage() if gather == "read" else TensorStorage(ds.data)
    rb = TensorDictReplayBuffer(storage=storage, writer=ImmutableDatasetWriter(), sampler=sampler,
                                batch_size=cfg["batch_size"], generator=torch.Generator().manual_seed(cfg["seed"]))
    seconds: dict[str, float] = defaultdict(float)
    _timed(rb._sampler, "sample", seconds, "sampler")
    _timed(rb._storage, "get", seconds, "gather")
    t = time.perf_counter()
    rb.sample()  # builds the sampler's index (and the subset's copy of the small entries)
    setup["first_draw_s"] = time.perf_counter() - t
    status = proc_status_mib("RssAnon", "RssFile")
    memory = {"private_after_setup": status["RssAnon"], "index_private": status["RssAnon"] - anon_start,
              "file_pages_after_setup": status["RssFile"]}
    peak_private = status["RssAnon"]
    draws = []
    draw = rb._sampler.sample

    def recording(*a, **k):
        out = draw(*a, **k)
        draws.append(out)
        return out

    def replaying(*a, **k):
        return draws.pop(0)

    passes, probes = {}, {}
    for name in ("cold", "warm", "uncached"):
        rb._sampler.sample = {"cold": recording, "warm": replaying, "uncached": draw}[name]
        seconds.clear()
        io0, busy = io_counters(), defaultdict(float)
        n = cfg["uncached_steps"] if name == "uncached" else cfg["steps"]
        for _ in range(n):
            if name == "uncached":
                _drop_pixels(ds)
            t = time.perf_counter()
            batch = rb.sample()
            t1 = time.perf_counter()
            step(loss, optimizer, batch)
            busy["sample"] += t1 - t
            busy["train"] += time.perf_counter() - t1
            peak_private = max(peak_private, proc_status_mib("RssAnon")["RssAnon"])
        io1 = io_counters()
        total = busy["sample"] + busy["train"]
        passes[name] = {
            "steps_per_s": n / total,
            "frames_per_s": n * cfg["batch_size"] * FRAMES_PER_SAMPLE[method] / total,
            "ms_per_step": {
                "sampler": 1e3 * seconds["sampler"] / n if name != "warm" else None,  # warm replays the draws
                "gather": 1e3 * seconds["gather"] / n,
                "buffer_other": 1e3 * (busy["sample"] - seconds["sampler"] - seconds["gather"]) / n,
                "train": 1e3 * busy["train"] / n,
                "total": 1e3 * total / n,
            },
            "disk_read_mib_per_step": (io1["read_bytes"] - io0["read_bytes"]) / n / 2**20,
            "major_faults_per_step": (io1["major_faults"] - io0["major_faults"]) / n,
        }
        if name == "cold":
            memory["file_pages_after_cold_pass"] = proc_status_mib("RssFile")["RssFile"]
        if probe is not None and name in ("cold", "warm"):
            t = time.perf_counter()
            probe(loss.encoder)
            probes[name] = time.perf_counter() - t
    status = proc_status_mib("VmHWM", "RssAnon", "RssFile")
    memory.update(peak_rss=status["VmHWM"], peak_private=max(peak_private, status["RssAnon"]))
    out = {"setup": setup, "passes": passes, "memory_mib": memory}
    if probe is not None:
        out["probe"] = {"init_s": setup["probe_init_s"], "call_s": probes,
                        "ms_per_step_at_every": {k: 1e3 * v / cfg["probe_every"] for k, v in probes.items()},
                        "every": cfg["probe_every"], "frames": probe.config()["frames"]}
    queue.put(out)


def scale(datasets: dict[int, Path], args) -> dict:
    cfg = {"threads": args.threads, "seed": args.seed, "batch_size": args.batch_size, "steps": args.scale_steps,
           "uncached_steps": args.uncached_steps, "probe_every": args.probe_every}
    runs: dict[tuple, dict] = {}
    configs = [(m, p) for m in args.methods for p in (False, True)]
    with tqdm(total=len(configs) * args.scale_rounds * len(datasets) * len(args.gathers), desc="scale runs") as bar:
        for method, probe in configs:
            for _ in range(args.scale_rounds):
                for gather in args.gathers:
                    for n, path in datasets.items():
                        out = in_fresh_process(_scale_child, str(path), method, probe, gather, cfg)
                        key = (method, probe, gather, n)
                        best = runs.get(key)
                        if best is None:
                            runs[key] = out
                        else:  # keep each pass's best round
                            for name, p in out["passes"].items():
                                if p["steps_per_s"] > best["passes"][name]["steps_per_s"]:
                                    best["passes"][name] = p
                            if "probe" in out:
                                for name, s in out["probe"]["call_s"].items():
                                    if s < best["probe"]["call_s"][name]:
                                        best["probe"]["call_s"][name] = s
                                        best["probe"]["ms_per_step_at_every"][name] = out["probe"]["ms_per_step_at_every"][name]
                        bar.update(1)
    smallest = min(datasets)
    results = {}
    for (method, probe, gather, n), out in runs.items():
        base = runs[(method, probe, gather, smallest)]["passes"]
        out["ratio_to_smallest"] = {name: p["steps_per_s"] / base[name]["steps_per_s"] for name, p in out["passes"].items()}
        results.setdefault(method, {}).setdefault("probe_on" if probe else "probe_off", {}).setdefault(gather, {})[str(n)] = out
    return results


def _print_scale(results: dict, args) -> None:
    smallest = min(args.sizes)
    for method, by_probe in results.items():
        per = args.batch_size * FRAMES_PER_SAMPLE[method]
        print(f"\nscale, method {method}: batch {args.batch_size} ({per} frames/step), {args.threads} thread(s), "
              f"{args.scale_steps} steps per pass ({args.uncached_steps} uncached), best of {args.scale_rounds} rounds")
        print(f"  {'frames':>9} {'probe':>5} {'gather':>6} | {'cold':>12} {'warm':>12} {'uncached':>12} | "
              f"{f'warm/{smallest // 1000}k':>8} {f'unc/{smallest // 1000}k':>8} | "
              f"{'draw':>5} {'gather':>6} {'other':>5} {'train':>6} {'probe':>5} | "
              f"{'disk MiB/step':>13} | {'peak RSS':>8} {'private':>7} {'mapped':>6} MiB")
        for probe_key, by_gather in by_probe.items():
            for gather, by_size in by_gather.items():
                for n, out in by_size.items():
                    p, r = out["passes"], out["ratio_to_smallest"]
                    w, c = p["warm"]["ms_per_step"], p["cold"]["ms_per_step"]
                    mem = out["memory_mib"]
                    probe_ms = out["probe"]["ms_per_step_at_every"]["warm"] if "probe" in out else 0.0
                    disk = f"{p['cold']['disk_read_mib_per_step']:.1f}/{p['uncached']['disk_read_mib_per_step']:.1f}"
                    rates = " ".join(f"{p[k]['steps_per_s']:5.1f} ({p[k]['frames_per_s']:4.0f})" for k in ("cold", "warm", "uncached"))
                    mapped = mem["file_pages_after_cold_pass"] - mem["file_pages_after_setup"]
                    print(f"  {int(n):>9,} {probe_key[6:]:>5} {gather:>6} | {rates} | {r['warm']:8.2f} {r['uncached']:8.2f} | "
                          f"{c['sampler']:5.2f} {w['gather']:6.2f} {w['buffer_other']:5.2f} {w['train']:6.1f} {probe_ms:5.2f} | {disk:>13} | {mem['peak_rss']:8.0f} {mem['peak_private']:7.0f} {mapped:6.0f}")
    print("  steps/s (frames/s) per pass; ms/step: draw, the sampler's index draw (cold pass); gather, storage.get (warm);")
    print("  other, the rest of rb.sample; train, forward/backward/update; probe, one warm probe measurement / probe.every;")
    print("  disk: MiB read from the disk per step, cold/uncached;")
    print("  mapped: dataset pages this process mapped during the cold pass (counted in its RSS)")
    for method, by_probe in results.items():
        if "probe_on" not in by_probe:
            continue
        for gather, by_size in by_probe["probe_on"].items():
            for n, out in by_size.items():
                pr = out["probe"]
                print(f"  probe, {method}, {gather}, {int(n):,} frames: set-up {pr['init_s']:.2f} s (+ first draw "
                      f"{out['setup']['first_draw_s']:.2f} s), one measurement of {pr['frames']} frames "
                      f"{pr['call_s']['cold']:.2f} s cold / {pr['call_s']['warm']:.2f} s warm")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[40_000, 600_000], help="dataset sizes (frames)")
    parser.add_argument("--data-dir", default="runs/bench_pretrain", help="where the datasets are written")
    parser.add_argument("--batch-size", type=int, default=32, help="triplets (vep) or frames (vr) per step")
    parser.add_argument("--steps", type=int, default=40, help="steps per throughput round")
    parser.add_argument("--rounds", type=int, default=3, help="throughput rounds")
    parser.add_argument("--methods", nargs="+", default=["vep", "vr"], choices=sorted(FRAMES_PER_SAMPLE))
    parser.add_argument("--gathers", nargs="+", default=["read"], choices=["read", "mmap"],
                        help="read: DatasetStorage (positional reads); mmap: a plain TensorStorage (the map)")
    parser.add_argument("--scale-steps", type=int, default=30, help="steps per pass of each scale run")
    parser.add_argument("--uncached-steps", type=int, default=10, help="steps of the uncached pass")
    parser.add_argument("--scale-rounds", type=int, default=2, help="scale runs per configuration (best kept)")
    parser.add_argument("--probe-every", type=int, default=1000, help="probe.every the probe's cost per step is given at")
    parser.add_argument("--threads", type=int, default=1, help="torch threads in each scale run")
    parser.add_argument("--skip-throughput", action="store_true", help="run the scale comparison only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the results to this file")
    args = parser.parse_args()

    datasets = {n: Path(args.data_dir) / f"frames_{n}" for n in sorted(args.sizes)}
    for n, path in datasets.items():
        make_dataset(path, n, args.seed)
    results = {
        "config": vars(args),
        "versions": package_versions(),
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": torch.get_num_threads()},
    }
    if not args.skip_throughput:
        results["throughput"] = throughput(OfflineDataset.load(datasets[max(args.sizes)]), args)
        t = results["throughput"]
        rate = t["steps_per_s"]
        print(f"\nvep step, ConvEncoder 84x84, batch {args.batch_size} triplets ({3 * args.batch_size} frames), dataset of {max(args.sizes):,} frames")
        print(f"  full step (memmap sample + gather + encode + loss + update): {rate['full']:.2f} steps/s")
        print(f"  same step on a batch in memory:                             {rate['in_memory']:.2f} steps/s")
        print(f"  full / in memory: {t['full_over_in_memory']:.1%} (target >= 85%); rb.sample alone {rate['sample_only']:.1f}/s")
    results["scale"] = scale(datasets, args)
    _print_scale(results["scale"], args)
    write_results(args.json, results)


if __name__ == "__main__":
    main()
