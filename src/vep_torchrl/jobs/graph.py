"""The job graph: jobs, their resources and dependencies, how each ended, and the local
executor that runs a graph's jobs one after another in this process."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any

from ..config_checks import check_at_most

#: the most CPUs a job, or an embedded Ray, may name (a job's threads are its CPUs)
MAX_CPUS = 4096

__all__ = [
    "Job",
    "JobGraph",
    "JobResult",
    "JobsFailedError",
    "LocalExecutor",
    "Resources",
    "job_threads",
    "raise_for_failures",
    "summary_table",
]


class JobsFailedError(RuntimeError):
    """Jobs of a graph failed for good (after their retries); the message names each with
    its log, and the jobs skipped because they depended on one.

    :func:`raise_for_failures` raises it from an executor's results.

    Examples:
        >>> from vep_torchrl.jobs import JobResult, JobsFailedError, raise_for_failures
        >>> results = {"collect": JobResult("collect", "failed", attempts=3, log="logs/collect.log",
        ...                                 error="ValueError: bad frames"),
        ...            "values": JobResult("values", "skipped", error="collect failed")}
        >>> try:
        ...     raise_for_failures(results, "runs/x", "the experiment")
        ... except JobsFailedError as err:
        ...     print(err)
        1 job(s) of runs/x failed for good: collect (ValueError: bad frames; log logs/collect.log); not
        run, as they depend on them: values. Fix the cause and run the experiment again: the finished
        jobs are skipped.
        >>> issubclass(JobsFailedError, RuntimeError)
        True
    """


@dataclass(frozen=True)
class Resources:
    """What a job needs of a machine: CPUs (also its torch and OpenMP thread count), GPUs
    and memory in GiB (``None``: no reservation). Ray schedules a job only where they are
    free; the local executor runs jobs one at a time and reads none of them.

    Args:
        cpus: the CPUs Ray reserves for the job, also its torch and OpenMP threads
            (:attr:`threads`: the whole CPUs, at least one).
        gpus: the GPUs Ray reserves for it (a fraction shares a GPU with other jobs).
        memory_gb: the memory Ray reserves for it, in GiB; ``None``: no reservation.

    :meth:`from_dict` builds one from a ``ray.resources.<stage>`` setting, checking each value.

    Examples:
        >>> from vep_torchrl.jobs import Resources
        >>> Resources().threads, Resources(cpus=2.5).threads
        (1, 2)
        >>> Resources.from_dict({"cpus": 4, "gpus": 0.5}, "ray.resources.train")
        Resources(cpus=4, gpus=0.5, memory_gb=None)
        >>> Resources.from_dict({"cpus": 0}, "ray.resources.train")
        Traceback (most recent call last):
        ...
        ValueError: ray.resources.train.cpus must be a number >= 1, got 0.
        >>> Resources.from_dict({"cores": 2}, "ray.resources.train")
        Traceback (most recent call last):
        ...
        ValueError: ray.resources.train: unknown setting(s) ['cores']; a job's resources are cpus, gpus
        and memory_gb.
    """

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
        for name, low, high in (("cpus", 1, MAX_CPUS), ("gpus", 0, 1024), ("memory_gb", 0, 1 << 20)):
            value = getattr(out, name)
            if value is None and name == "memory_gb":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < low:
                raise ValueError(f"{where}.{name} must be a number >= {low}, got {value!r}.")
            check_at_most(f"{where}.{name}", value, high)
        return out

    @property
    def threads(self) -> int:
        """The torch / OpenMP threads of a job given these CPUs (at least one)."""
        return max(1, int(self.cpus))


@dataclass(frozen=True)
class Job:
    """``fn(**kwargs)``, named ``name`` (unique in its graph; also its log's path under the
    log folder, ``<name>.log``). ``fn`` is a module-level function and ``kwargs`` plain data,
    so the job pickles by reference and runs in any process that imports the package.

    Calling the job calls ``fn(**kwargs)`` and returns what it returns. A graph makes its
    jobs (:meth:`JobGraph.add`), checking the name and the dependencies.

    Args:
        name: the job's name, a relative path (e.g. ``train/vep/Phoenix/seed_0``).
        fn: the module-level function the job calls.
        kwargs: its keyword arguments, plain data.
        deps: the names of the jobs that must finish before this one starts.
        resources: what it needs of a machine (:class:`Resources`; one CPU by default).

    Examples:
        >>> import json, pickle
        >>> from vep_torchrl.jobs import Job, Resources
        >>> job = Job("parse", json.loads, {"s": "[1, 2]"}, resources=Resources(cpus=2))
        >>> job()
        [1, 2]
        >>> pickle.loads(pickle.dumps(job))(), job.deps, job.resources.threads
        ([1, 2], (), 2)
    """

    name: str
    fn: Callable[..., Any]
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    deps: tuple[str, ...] = ()
    resources: Resources = Resources()

    def __call__(self) -> Any:
        return self.fn(**self.kwargs)


class JobGraph:
    """Jobs and their dependencies, in the order they were added (a topological order:
    :meth:`add` refuses a dependency not added before).

    ``add(name, fn, kwargs, deps=..., resources=...)`` adds a :class:`Job` and returns it;
    a graph iterates over its jobs in order, ``graph[name]`` is one, :attr:`names` their
    names, :meth:`ready` the jobs that may start and :meth:`dependants` those a failure
    holds back. The executors (:class:`LocalExecutor`, :class:`RayExecutor`) run it.

    Examples:
        >>> import json
        >>> from vep_torchrl.jobs import JobGraph
        >>> graph = JobGraph()
        >>> _ = graph.add("a", json.loads, {"s": "1"})
        >>> _ = graph.add("b", json.loads, {"s": "2"}, deps=["a"])
        >>> _ = graph.add("c", json.loads, {"s": "3"}, deps=["a"])
        >>> _ = graph.add("d", json.loads, {"s": "4"}, deps=["b", "c"])
        >>> len(graph), graph.names, graph["d"].deps
        (4, ['a', 'b', 'c', 'd'], ('b', 'c'))
        >>> graph.ready(finished={"a"}, started={"a"}), graph.dependants("b")
        (['b', 'c'], ['d'])
        >>> graph.add("e", json.loads, {"s": "5"}, deps=["z"])
        Traceback (most recent call last):
        ...
        ValueError: job 'e' depends on ['z'], which are not in the graph yet; add them first.
    """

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
    ``seconds`` is its last attempt's, which began at ``started_at`` (seconds since the epoch).

    Args:
        name: the job's name.
        status: ``ok``, ``failed`` or ``skipped``.
        seconds: how long its last attempt ran.
        started_at: when its last attempt began, seconds since the epoch (``None``: not known).
        attempts: how many times it ran (0 for a skipped job).
        log: its log file (the Ray executor's; ``None`` for the local executor's jobs).
        error: why it failed, or which job it depended on failed.
        value: what it returned.

    :meth:`row` is the result without its value, a row of the executor's ``summary.json``.

    Examples:
        >>> from vep_torchrl.jobs import JobResult
        >>> result = JobResult("values", "ok", seconds=1.5, attempts=1, value={"frames": 200})
        >>> result.status, result.value
        ('ok', {'frames': 200})
        >>> result.row()
        {'name': 'values', 'status': 'ok', 'seconds': 1.5, 'started_at': None, 'attempts': 1, 'log': None,
         'error': None}
    """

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
    folder), ``rerun`` what to run again once the cause is fixed (``"the experiment"``).

    Args:
        results: how each job ended, as an executor returns it.
        where: the run, named in the message.
        rerun: what to run again, named in the message.

    Examples:
        >>> from vep_torchrl.jobs import JobResult, raise_for_failures
        >>> ok = {"collect": JobResult("collect", "ok", attempts=1)}
        >>> raise_for_failures(ok, "runs/x", "the experiment") is None  # nothing failed: nothing raised
        True
        >>> failed = {**ok, "values": JobResult("values", "failed", attempts=1, log="logs/values.log",
        ...                                     error="OSError: disk full.")}
        >>> raise_for_failures(failed, "runs/x", "the experiment")
        Traceback (most recent call last):
        ...
        vep_torchrl.jobs.graph.JobsFailedError: 1 job(s) of runs/x failed for good: values (OSError: disk
        full; log logs/values.log). Fix the cause and run the experiment again: the finished jobs are skipped.
    """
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
    """One markdown row per job: job, status, seconds, attempts, log.

    Args:
        results: how each job ended, as an executor returns it.

    Returns:
        The table, a header and one line per job (a failed or skipped job's status names
        its error); the Ray executor prints it at the end of a run.

    Examples:
        >>> from vep_torchrl.jobs import JobResult, summary_table
        >>> print(summary_table({"a": JobResult("a", "ok", 2.04, attempts=1, log="logs/a.log"),
        ...                      "b": JobResult("b", "skipped", error="a failed")}))
        | job | status | seconds | attempts | log |
        |---|---|---:|---:|---|
        | a | ok | 2.0 | 1 | logs/a.log |
        | b | skipped: a failed | 0.0 | 0 |  |
    """
    lines = ["| job | status | seconds | attempts | log |", "|---|---|---:|---:|---|"]
    for r in results.values():
        status = r.status if r.error is None else f"{r.status}: {r.error}"
        lines.append(f"| {r.name} | {status} | {r.seconds:.1f} | {r.attempts} | {r.log or ''} |")
    return "\n".join(lines)


@contextlib.contextmanager
def job_threads(resources: Resources) -> Iterator[int]:
    """Run the block with the torch and OpenMP threads ``resources`` names
    (:attr:`Resources.threads`; ``OMP_NUM_THREADS`` and ``MKL_NUM_THREADS`` too, for the
    child processes a job starts), restoring this process's afterwards: a job's arithmetic
    is then fixed by its config, whichever executor runs it.

    Args:
        resources: the job's resources; its threads are :attr:`Resources.threads`.

    Returns:
        A context manager whose value is the number of threads the block runs with.

    Examples:
        >>> import os, torch
        >>> from vep_torchrl.jobs import Resources, job_threads
        >>> before = torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")
        >>> with job_threads(Resources(cpus=2)) as threads:
        ...     print(threads, torch.get_num_threads(), os.environ["OMP_NUM_THREADS"])
        2 2 2
        >>> (torch.get_num_threads(), os.environ.get("OMP_NUM_THREADS")) == before  # restored
        True
    """
    import torch

    threads = resources.threads
    saved_env = {k: os.environ.get(k) for k in _THREAD_VARIABLES}
    saved = torch.get_num_threads()
    os.environ.update({k: str(threads) for k in _THREAD_VARIABLES})
    torch.set_num_threads(threads)
    try:
        yield threads
    finally:
        torch.set_num_threads(saved)
        for key, value in saved_env.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


#: the environment variables that carry a job's thread count to the processes it starts
_THREAD_VARIABLES = ("OMP_NUM_THREADS", "MKL_NUM_THREADS")


class LocalExecutor:
    """Runs a graph's jobs one after another in this process, in the graph's order, their
    output on this process's terminal; the first failure propagates (the jobs after it do
    not run). Each job runs with the threads its resources name (:func:`job_threads`), as
    on Ray, so that both executors give the same numbers.

    ``run(graph, on_done=None)`` returns ``{name: JobResult}`` in graph order; ``on_done``
    is called with each job's result as soon as it has finished. The executor takes no
    arguments: the jobs run here, so their functions may be any callables.

    Examples:
        >>> from vep_torchrl.jobs import JobGraph, LocalExecutor, Resources
        >>> def square(x):
        ...     return x * x
        >>> def threads():
        ...     import torch
        ...     return torch.get_num_threads()
        >>> graph = JobGraph()
        >>> _ = graph.add("square", square, {"x": 3})
        >>> _ = graph.add("threads", threads, resources=Resources(cpus=2), deps=["square"])
        >>> finished = []
        >>> results = LocalExecutor().run(graph, on_done=lambda r: finished.append(r.name))
        >>> [(r.name, r.status, r.value, r.attempts) for r in results.values()], finished
        ([('square', 'ok', 9, 1), ('threads', 'ok', 2, 1)], ['square', 'threads'])
        >>> _ = graph.add("fails", square, {"x": None})
        >>> LocalExecutor().run(graph)  # the first failure propagates
        Traceback (most recent call last):
        ...
        TypeError: unsupported operand type(s) for *: 'NoneType' and 'NoneType'
    """

    def run(self, graph: JobGraph, on_done: OnDone | None = None) -> dict[str, JobResult]:
        """Run every job; returns how each ended, in graph order. ``on_done`` is called with
        each job's result as soon as it has finished, before the next one starts."""
        results = {}
        for job in graph:
            started = time.perf_counter()
            with job_threads(job.resources):
                value = job()
            results[job.name] = JobResult(job.name, "ok", time.perf_counter() - started, attempts=1, value=value)
            if on_done is not None:
                on_done(results[job.name])
        return results

