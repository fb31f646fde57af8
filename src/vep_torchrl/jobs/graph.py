"""The job graph: jobs, their resources and dependencies, how each ended, and the local
executor that runs a graph's jobs one after another in this process."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "Job",
    "JobGraph",
    "JobResult",
    "JobsFailedError",
    "LocalExecutor",
    "Resources",
    "raise_for_failures",
    "summary_table",
]


class JobsFailedError(RuntimeError):
    """Jobs of a graph failed for good (after their retries); the message names each with
    its log, and the jobs skipped because they depended on one."""


@dataclass(frozen=True)
class Resources:
    """What a job needs of a machine: CPUs (also its torch and OpenMP thread count), GPUs
    and memory in GiB (``None``: no reservation). Ray schedules a job only where they are
    free; the local executor runs jobs one at a time and reads none of them."""

    cpus: float = 1.0
    gpus: float = 0.0
    memory_gb: float | None = None

    @classmethod
    def from_dict(cls, settings: Any, where: str) -> Resources:
        """From ``{cpus, gpus, memory_gb}`` (each optional); ``where`` names the setting in errors."""
        if not isinstance(settings, Mapping):
            raise ValueError(f"{where} must be a mapping of cpus, gpus and memory_gb, got {settings!r}.")
        unknown = sorted(set(settings) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"{where}: unknown setting(s) {unknown}; a job's resources are cpus, gpus and memory_gb.")
        out = cls(**settings)
        for name, low in (("cpus", 1), ("gpus", 0), ("memory_gb", 0)):
            value = getattr(out, name)
            if value is None and name == "memory_gb":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
                raise ValueError(f"{where}.{name} must be a number >= {low}, got {value!r}.")
        return out

    @property
    def threads(self) -> int:
        """The torch / OpenMP threads of a job given these CPUs (at least one)."""
        return max(1, int(self.cpus))


@dataclass(frozen=True)
class Job:
    """``fn(**kwargs)``, named ``name`` (unique in its graph; also its log's path under the
    log folder, ``<name>.log``). ``fn`` is a module-level function and ``kwargs`` plain data,
    so the job pickles by reference and runs in any process that imports the package."""

    name: str
    fn: Callable[..., Any]
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    deps: tuple[str, ...] = ()
    resources: Resources = Resources()

    def __call__(self) -> Any:
        return self.fn(**self.kwargs)


class JobGraph:
    """Jobs and their dependencies, in the order they were added (a topological order:
    :meth:`add` refuses a dependency not added before)."""

    def __init__(self) -> None:
        self._jobs: dict[str, Job] = {}

    def add(self, name: str, fn: Callable[..., Any], kwargs: Mapping[str, Any] | None = None, *,
            deps: tuple[str, ...] | list[str] = (), resources: Resources = Resources()) -> Job:
        if not name or name.startswith("/") or ".." in name.split("/"):
            raise ValueError(f"a job's name is a relative path of its log (e.g. train/vep/Phoenix/seed_0), got {name!r}.")
        if name in self._jobs:
            raise ValueError(f"the graph already has a job named {name!r}.")
        unknown = [d for d in deps if d not in self._jobs]
        if unknown:
            raise ValueError(f"job {name!r} depends on {unknown}, which are not in the graph yet; add them first.")
        job = Job(name, fn, dict(kwargs or {}), tuple(dict.fromkeys(deps)), resources)
        self._jobs[name] = job
        return job

    def __iter__(self) -> Iterator[Job]:
        return iter(self._jobs.values())

    def __len__(self) -> int:
        return len(self._jobs)

    def __getitem__(self, name: str) -> Job:
        return self._jobs[name]

    @property
    def names(self) -> list[str]:
        return list(self._jobs)

    def dependants(self, name: str) -> list[str]:
        """Every job that depends on ``name``, directly or through others, in graph order."""
        hit = {name}
        for job in self._jobs.values():  # graph order: a job's dependencies come before it
            if any(d in hit for d in job.deps):
                hit.add(job.name)
        return [n for n in self._jobs if n in hit and n != name]

    def ready(self, finished: set[str], started: set[str]) -> list[str]:
        """The jobs not ``started`` whose dependencies have all ``finished``, in graph order."""
        return [j.name for j in self._jobs.values()
                if j.name not in started and all(d in finished for d in j.deps)]


@dataclass
class JobResult:
    """How a job ended: ``ok`` (``value`` is what it returned), ``failed`` (``error``, after
    ``attempts`` tries) or ``skipped`` (a job it depends on failed; ``error`` names it);
    ``seconds`` is its last attempt's, which began at ``started_at`` (seconds since the epoch)."""

    name: str
    status: str
    seconds: float = 0.0
    started_at: float | None = None
    attempts: int = 0
    log: str | None = None
    error: str | None = None
    value: Any = None

    def row(self) -> dict[str, Any]:
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "value"}


#: what the executors call in the driver as each job finishes well, with its result
OnDone = Callable[[JobResult], None]


def raise_for_failures(results: Mapping[str, JobResult], where: str, rerun: str) -> None:
    """Raise :class:`JobsFailedError` if a job of ``results`` failed for good, naming each
    with its error and log, and the jobs skipped for it; ``where`` names the run (its
    folder), ``rerun`` what to run again once the cause is fixed (``"the experiment"``)."""
    failed = [r for r in results.values() if r.status == "failed"]
    if not failed:
        return
    skipped = [r.name for r in results.values() if r.status == "skipped"]
    raise JobsFailedError(
        f"{len(failed)} job(s) of {where} failed for good: "
        + "; ".join(f"{r.name} ({r.error.rstrip('.')}; log {r.log})" for r in failed)
        + (f"; not run, as they depend on them: {', '.join(skipped)}" if skipped else "")
        + f". Fix the cause and run {rerun} again: the finished jobs are skipped.")


def summary_table(results: Mapping[str, JobResult]) -> str:
    """One markdown row per job: job, status, seconds, attempts, log."""
    lines = ["| job | status | seconds | attempts | log |", "|---|---|---:|---:|---|"]
    for r in results.values():
        status = r.status if r.error is None else f"{r.status}: {r.error}"
        lines.append(f"| {r.name} | {status} | {r.seconds:.1f} | {r.attempts} | {r.log or ''} |")
    return "\n".join(lines)


class LocalExecutor:
    """Runs a graph's jobs one after another in this process, in the graph's order, their
    output on this process's terminal; the first failure propagates (the jobs after it do
    not run), and no job's threads are changed (each has the whole machine)."""

    def run(self, graph: JobGraph, on_done: OnDone | None = None) -> dict[str, JobResult]:
        """Run every job; returns how each ended, in graph order. ``on_done`` is called with
        each job's result as soon as it has finished, before the next one starts."""
        results = {}
        for job in graph:
            started = time.perf_counter()
            value = job()
            results[job.name] = JobResult(job.name, "ok", time.perf_counter() - started, attempts=1, value=value)
            if on_done is not None:
                on_done(results[job.name])
        return results

