"""The Ray executor against the local one on a grid of equal single-threaded jobs, and
Ray's per-job scheduling overhead (docs/running_at_scale.md).

Each job is a fixed amount of single-threaded torch work (float32 matrix products, one
thread: what a one-CPU job of the experiment does). Measured in this process, alternating
the two executors for ``--rounds`` rounds:

- the grid's wall-clock on the local executor (one job after another, here) and on an
  embedded Ray of ``--cpus`` CPUs (started once, before the rounds: ``ray_init_s``);
- the same grid on a pool of ``--cpus`` plain processes (``multiprocessing``, started and
  warmed before the clock, no Ray): what the machine allows in parallel at that moment,
  which a machine shared with other work makes far less than ``--cpus`` times one core;
- Ray's overhead per job: a chain of ``--chain`` jobs that do nothing, each depending on
  the one before (so none overlaps another), divided by its length: submission, a worker's
  turn, the log redirection, the result's way back.

    python benchmarks/bench_experiment.py                         # 4 jobs of ~4 s, 2 CPUs
    python benchmarks/bench_experiment.py --jobs 8 --seconds 20 --json out.json

Targets (a 2-core machine): the grid on Ray <= 0.6x the local time; overhead < 2 s per job.
"""

from __future__ import annotations

import argparse
import io
import multiprocessing as mp
import os
import platform
import statistics
import tempfile
import time

import torch

from _common import write_results
from vep_torchrl.data.schema import package_versions
from vep_torchrl.jobs import JobGraph, LocalExecutor, RayExecutor, init_ray


def matmuls(n: int, size: int = 256) -> float:
    """``n`` products of two ``size`` x ``size`` matrices on this process's torch threads."""
    gen = torch.Generator().manual_seed(0)
    a, b = torch.randn(size, size, generator=gen), torch.randn(size, size, generator=gen)
    for _ in range(n):
        a = torch.tanh(a @ b)
    return float(a.sum())


def _one_thread(_: int) -> None:
    torch.set_num_threads(1)


def nothing() -> None:
    return None


def grid(jobs: int, work: int) -> JobGraph:
    graph = JobGraph()
    for i in range(jobs):
        graph.add(f"grid/job_{i}", matmuls, {"n": work})
    return graph


def chain(length: int) -> JobGraph:
    graph = JobGraph()
    for i in range(length):
        graph.add(f"chain/job_{i}", nothing, deps=[f"chain/job_{i - 1}"] if i else [])
    return graph


def _calibrate(seconds: float) -> int:
    """The matrix products one thread does in about ``seconds`` here."""
    torch.set_num_threads(1)
    started = time.perf_counter()
    matmuls(200)
    return max(1, round(200 * seconds / (time.perf_counter() - started)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--jobs", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=4.0, help="one job's work, on one thread, calibrated here")
    parser.add_argument("--cpus", type=int, default=2, help="the embedded Ray's CPUs")
    parser.add_argument("--chain", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", default=None)
    args = parser.parse_args()

    work = _calibrate(args.seconds)
    started = time.perf_counter()
    ray = init_ray(num_cpus=args.cpus)  # as the executor starts it
    init_s = time.perf_counter() - started
    logs = tempfile.mkdtemp(prefix="bench_experiment_")
    ray_executor = RayExecutor(logs, out=io.StringIO())  # its progress lines and tables, unprinted
    ray_executor.run(grid(args.cpus, max(1, work // 10)))  # warm-up: each worker imports torch and the package once
    pool = mp.get_context("spawn").Pool(args.cpus)
    pool.map(_one_thread, range(args.cpus), chunksize=1)  # started, torch imported, one thread each
    rows: dict[str, list[float]] = {"local_s": [], "ray_s": [], "pool_s": [], "ray_overhead_per_job_s": []}
    for _ in range(args.rounds):
        torch.set_num_threads(1)  # the local jobs on one thread too, as Ray's one-CPU jobs
        started = time.perf_counter()
        LocalExecutor().run(grid(args.jobs, work))
        rows["local_s"].append(time.perf_counter() - started)
        started = time.perf_counter()
        results = ray_executor.run(grid(args.jobs, work))
        rows["ray_s"].append(time.perf_counter() - started)
        assert all(r.status == "ok" for r in results.values())
        started = time.perf_counter()
        pool.map(matmuls, [work] * args.jobs, chunksize=1)
        rows["pool_s"].append(time.perf_counter() - started)
        started = time.perf_counter()
        ray_executor.run(chain(args.chain))
        rows["ray_overhead_per_job_s"].append((time.perf_counter() - started) / args.chain)
    ray.shutdown()
    pool.close()

    ratio = statistics.median(r / loc for r, loc in zip(rows["ray_s"], rows["local_s"], strict=True))
    pool_ratio = statistics.median(p / loc for p, loc in zip(rows["pool_s"], rows["local_s"], strict=True))
    overhead = statistics.median(rows["ray_overhead_per_job_s"])
    load = os.getloadavg()
    print(f"\n{args.jobs} jobs of {work} matrix products (~{args.seconds:g} s on one thread), embedded Ray of {args.cpus} CPUs, "
          f"median of {args.rounds} rounds; load average {load[0]:.1f}")
    print(f"local executor     {statistics.median(rows['local_s']):7.2f} s")
    print(f"ray executor       {statistics.median(rows['ray_s']):7.2f} s   {ratio:.2f}x local   (target <= 0.6x)")
    print(f"plain process pool {statistics.median(rows['pool_s']):7.2f} s   {pool_ratio:.2f}x local   (what the machine allows now)")
    print(f"ray per-job overhead {overhead:5.2f} s                  (target < 2 s)")
    print(f"ray.init            {init_s:6.2f} s (once per run of the experiment)")
    write_results(args.json, {
        "config": {**vars(args), "matmuls_per_job": work},
        "seconds": rows,
        "ray_init_s": init_s,
        "ratio_ray_vs_local": ratio,
        "ratio_pool_vs_local": pool_ratio,
        "ray_overhead_per_job_s": overhead,
        "targets": {"ratio_ray_vs_local": 0.6, "ray_overhead_per_job_s": 2.0},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "load_average": load},
        "versions": {**package_versions(), "ray": ray.__version__},
    })


if __name__ == "__main__":
    main()
