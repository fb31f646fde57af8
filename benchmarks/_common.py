"""What the benchmark scripts share: /proc memory readings, fresh child processes, JSON results."""

from __future__ import annotations

import json
import multiprocessing as mp
from typing import Any


def proc_status_mib(*keys: str) -> dict[str, float]:
    """Entries of /proc/self/status in MiB (VmHWM: this process image's peak RSS; ru_maxrss
    would carry the parent's peak over exec; RssAnon / RssFile: private and file pages now)."""
    out = {}
    with open("/proc/self/status") as f:
        for line in f:
            key = line.split(":")[0]
            if key in keys:
                out[key] = int(line.split()[1]) / 1024
    missing = set(keys) - set(out)
    if missing:
        raise RuntimeError(f"no {sorted(missing)} in /proc/self/status")
    return out


def in_fresh_process(target, *args) -> Any:
    """Run ``target(*args, queue)`` in a spawned process and return what it puts on the queue."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=target, args=(*args, queue))
    proc.start()
    out = queue.get()
    proc.join()
    return out


def write_results(path: str | None, results: dict[str, Any]) -> None:
    if path:
        with open(path, "w") as f:
            json.dump(results, f, indent=2, default=str)
        print(f"\nwritten to {path}")
