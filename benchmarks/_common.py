"""What the benchmark scripts share: /proc memory readings, fresh child processes, JSON results."""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import resource
from pathlib import Path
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


def evict_page_cache(*paths: str | os.PathLike) -> None:
    """Drop the page-cache pages of the files under ``paths`` (``POSIX_FADV_DONTNEED``:
    clean pages no process maps are dropped; no privileges needed, unlike drop_caches), so
    that the next reads come from the disk: a first pass over a dataset measured cold."""
    for root in paths:
        root = Path(root)
        for file in [root] if root.is_file() else (p for p in root.rglob("*") if p.is_file()):
            fd = os.open(file, os.O_RDONLY)
            try:
                os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            finally:
                os.close(fd)


def io_counters() -> dict[str, int]:
    """Bytes this process caused to be read from the disk (``/proc/self/io`` read_bytes:
    page-cache misses, by reads or by page faults on a map) and its major page faults."""
    with open("/proc/self/io") as f:
        fields = dict(line.split(": ") for line in f.read().splitlines())
    return {"read_bytes": int(fields["read_bytes"]), "major_faults": resource.getrusage(resource.RUSAGE_SELF).ru_majflt}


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
