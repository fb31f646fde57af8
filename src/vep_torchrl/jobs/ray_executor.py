"""The Ray executor: running a job graph's independent jobs in parallel on Ray (embedded on
this machine or a cluster), with retries, a log per job and a progress display, and the
``ray`` section's settings."""

from __future__ import annotations

import contextlib
import gc
import os
import socket
import sys
import time
import traceback
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, TextIO

from ..config_checks import check_at_most
from ..data.schema import strict_json
from .graph import MAX_CPUS, Job, JobGraph, JobResult, OnDone, Resources, job_threads, summary_table

__all__ = ["RAY_DEFAULTS", "MissingExtraError", "RayExecutor", "check_ray_settings", "check_reachable", "import_ray",
           "init_ray"]

#: the ``ray`` section's settings and their defaults (docs/running_at_scale.md)
RAY_DEFAULTS: dict[str, Any] = {"address": None, "num_cpus": None, "max_parallel": None, "retries": 2, "resources": {}}


class MissingExtraError(ImportError, RuntimeError):
    """An optional dependency is not installed; the message names the pip extra (the
    command exits 1 with it).

    An ``ImportError`` (so ``except ImportError`` catches it) and a ``RuntimeError``;
    :func:`import_ray` raises it where Ray is missing.

    Examples:
        >>> import sys
        >>> from vep_torchrl.jobs import MissingExtraError, import_ray
        >>> saved = sys.modules.pop("ray", None)
        >>> sys.modules["ray"] = None  # `import ray` now fails, as where Ray is not installed
        >>> try:
        ...     import_ray()
        ... except MissingExtraError as err:
        ...     print(err)
        ... finally:
        ...     del sys.modules["ray"]
        ...     if saved is not None:
        ...         sys.modules["ray"] = saved
        executor: ray needs Ray, which is not installed: pip install 'vep-torchrl[ray]' (or pip install
        'ray>=2.40,<3').
        >>> issubclass(MissingExtraError, ImportError), issubclass(MissingExtraError, RuntimeError)
        (True, True)
    """


def import_ray():
    """The ``ray`` module, or a :class:`MissingExtraError` that names the extra to install.

    Returns:
        The ``ray`` module (imported, not initialised: :func:`init_ray` starts it).

    Examples:
        >>> from vep_torchrl.jobs import import_ray
        >>> ray = import_ray()
        >>> ray.__name__, callable(ray.init)
        ('ray', True)
    """
    try:
        import ray
    except ImportError:
        raise MissingExtraError("executor: ray needs Ray, which is not installed: pip install 'vep-torchrl[ray]' "
                                "(or pip install 'ray>=2.40,<3').") from None
    return ray


def init_ray(address: str | None = None, num_cpus: int | None = None):
    """Start an embedded Ray on this machine (``address=None``, ``num_cpus`` of its CPUs,
    or all) or join a cluster (``address``); returns the ``ray`` module.

    The embedded Ray runs its jobs at this process's priority: Ray renices its workers to
    15 by default, which on a machine shared with other work starves them (the local
    executor's jobs run at the caller's priority). A cluster keeps the settings its nodes
    were started with.

    Args:
        address: ``None`` for an embedded Ray on this machine; ``"auto"`` or
            ``ray://HOST:PORT`` for a cluster.
        num_cpus: the embedded Ray's CPUs (``None``: all of the machine's).

    Returns:
        The ``ray`` module, initialised (``ray.shutdown()`` stops it).

    Examples:
        An embedded Ray of one CPU (a :class:`RayExecutor` made now would run on it):

        >>> from vep_torchrl.jobs import init_ray
        >>> ray = init_ray(num_cpus=1)
        >>> ray.is_initialized(), ray.cluster_resources()["CPU"]
        (True, 1.0)
        >>> ray.shutdown()
        >>> ray.is_initialized()
        False
    """
    ray = import_ray()
    embedded = {"num_cpus": num_cpus, "_system_config": {"worker_niceness": 0}} if address is None else {}
    ray.init(address=address, include_dashboard=False, log_to_driver=False, logging_level="WARNING", **embedded)
    return ray


def _cluster_address(address: str) -> tuple[str, int] | None:
    """``(host, port)`` that ``address`` leads to: ``ray://HOST:PORT`` (the client server,
    port 10001 by default), ``HOST:PORT`` (the GCS), ``auto`` (``RAY_ADDRESS``, else the
    cluster this machine started, ``/tmp/ray/ray_current_cluster``); None for an ``auto``
    that finds none."""
    if address == "auto":
        found = os.environ.get("RAY_ADDRESS", "").strip()
        if not found or found == "auto":
            try:
                found = Path("/tmp/ray/ray_current_cluster").read_text().strip()
            except OSError:
                return None
        address = found
    client = address.startswith("ray://")
    hostport = address.removeprefix("ray://").split("/")[0]
    host, sep, port = hostport.rpartition(":")
    if not sep:
        host, port = hostport, "10001" if client else "6379"
    if not port.isdigit() or not host:
        raise ValueError(f"ray.address {address!r} is not HOST:PORT, ray://HOST:PORT or auto.")
    return host.strip("[]"), int(port)


def check_reachable(address: str | None, timeout_s: float = 5.0) -> None:
    """Raise ``ConnectionError`` naming ``address`` unless a Ray cluster answers there
    within ``timeout_s`` (a short TCP connect to its GCS or client server), so that an
    experiment refuses within seconds, before it claims its folder (Ray itself retried
    for minutes); ``None`` (an embedded Ray) needs none.

    Args:
        address: the ``ray.address`` setting: ``None``, ``auto``, ``HOST:PORT`` (the GCS)
            or ``ray://HOST:PORT`` (the client server).
        timeout_s: how long to wait for the connection.

    Raises ``ValueError`` for an address of none of these forms.

    Examples:
        >>> from vep_torchrl.jobs import check_reachable
        >>> check_reachable(None) is None  # an embedded Ray: nothing to reach
        True
        >>> check_reachable("127.0.0.1:1", timeout_s=1)  # no Ray cluster listens on port 1
        Traceback (most recent call last):
        ...
        ConnectionError: no Ray cluster answers at ray.address '127.0.0.1:1' (127.0.0.1:1: ... within 1 s):
        start it, or fix the address; nothing was written.
        >>> check_reachable("ray://head:client")
        Traceback (most recent call last):
        ...
        ValueError: ray.address 'ray://head:client' is not HOST:PORT, ray://HOST:PORT or auto.
    """
    if address is None:
        return
    target = _cluster_address(address)
    if target is None:
        raise ConnectionError("ray.address is auto, and no Ray cluster runs here (no RAY_ADDRESS, no "
                              "/tmp/ray/ray_current_cluster): start one (ray start --head), give its address, or use "
                              "ray.address: null for an embedded Ray; nothing was written.")
    try:
        with socket.create_connection(target, timeout=timeout_s):
            pass
    except OSError as err:
        raise ConnectionError(f"no Ray cluster answers at ray.address {address!r} ({target[0]}:{target[1]}: "
                              f"{err.strerror or err} within {timeout_s:g} s): start it, or fix the address; nothing "
                              "was written.") from None


def check_ray_settings(settings: Any, stages: tuple[str, ...] | list[str]) -> None:
    """Raise ``ValueError`` naming the setting where the ``ray`` section (over
    :data:`RAY_DEFAULTS`) is wrong; ``resources`` may name only ``stages``.

    Args:
        settings: the ``ray`` section (``address``, ``num_cpus``, ``max_parallel``,
            ``retries``, ``resources``; each optional).
        stages: the stages ``resources`` may set (each to :class:`Resources` settings).

    Examples:
        >>> from vep_torchrl.jobs import RAY_DEFAULTS, check_ray_settings
        >>> sorted(RAY_DEFAULTS)
        ['address', 'max_parallel', 'num_cpus', 'resources', 'retries']
        >>> check_ray_settings({"num_cpus": 4, "resources": {"train": {"cpus": 2}}}, ["collect", "train"])
        >>> check_ray_settings({"retries": -1}, ["train"])
        Traceback (most recent call last):
        ...
        ValueError: ray.retries must be an integer >= 0, got -1.
        >>> check_ray_settings({"address": "auto", "num_cpus": 4}, ["train"])
        Traceback (most recent call last):
        ...
        ValueError: ray.num_cpus sizes an embedded Ray; a cluster (ray.address) has the CPUs its nodes were
        started with: drop one of them.
        >>> check_ray_settings({"resources": {"trian": {"cpus": 2}}}, ["collect", "train"])
        Traceback (most recent call last):
        ...
        ValueError: ray.resources: unknown stage 'trian'; the stages are ['collect', 'train'].
    """
    if not isinstance(settings, Mapping):
        raise ValueError(f"ray must be a mapping of {sorted(RAY_DEFAULTS)}, got {settings!r}.")
    unknown = sorted(set(settings) - set(RAY_DEFAULTS))
    if unknown:
        raise ValueError(f"ray: unknown setting(s) {unknown}; known: {sorted(RAY_DEFAULTS)}.")
    settings = {**RAY_DEFAULTS, **settings}
    address = settings.get("address")
    if address is not None and (not isinstance(address, str) or not address.strip()):
        raise ValueError(f"ray.address must be null (an embedded Ray on this machine), auto (the cluster this machine "
                         f"belongs to) or ray://HOST:PORT, got {address!r}.")
    for name, low in (("num_cpus", 1), ("max_parallel", 1), ("retries", 0)):
        value = settings.get(name)
        if value is None and name != "retries":
            continue
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"ray.{name} must be an integer >= {low}{'' if name == 'retries' else ' or null'}, got {value!r}.")
    check_at_most("ray.num_cpus", settings.get("num_cpus"), MAX_CPUS, "the CPUs of an embedded Ray on this machine")
    check_at_most("ray.max_parallel", settings.get("max_parallel"), 100_000)
    check_at_most("ray.retries", settings.get("retries"), 100)
    if address is not None and settings.get("num_cpus") is not None:
        raise ValueError("ray.num_cpus sizes an embedded Ray; a cluster (ray.address) has the CPUs its nodes were "
                         "started with: drop one of them.")
    resources = settings.get("resources") or {}
    if not isinstance(resources, Mapping):
        raise ValueError(f"ray.resources must map stages to {{cpus, gpus, memory_gb}}, got {resources!r}.")
    for stage, spec in resources.items():
        if stage not in stages:
            raise ValueError(f"ray.resources: unknown stage {stage!r}; the stages are {list(stages)}.")
        Resources.from_dict(spec, f"ray.resources.{stage}")


def _log_path(log_dir: Path, name: str) -> Path:
    return log_dir / f"{name}.log"


@contextlib.contextmanager
def _output_to(log: Path) -> Iterator[None]:
    """Send this process's stdout and stderr, at the file-descriptor level (so that C
    libraries and child processes follow), to the end of ``log`` while the block runs."""
    log.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o666)
    try:
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        yield
    finally:
        sys.stdout.flush()
        sys.stderr.flush()
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for f in (fd, *saved):
            os.close(f)


def _run_in_worker(job: Job, log: str, attempt: int) -> dict[str, Any]:
    """Run ``job`` in a Ray worker: its output to ``log``, its threads from its CPUs;
    returns its value and how long it took (measured here, not counting the queue)."""
    with job_threads(job.resources) as threads, _output_to(Path(log)):
        print(f"== {job.name}: attempt {attempt}, pid {os.getpid()} on {socket.gethostname()}, {threads} thread(s), "
              f"{time.strftime('%Y-%m-%d %H:%M:%S')} ==", flush=True)
        started, started_at = time.perf_counter(), time.time()
        try:
            value = job()
        except BaseException:
            traceback.print_exc()
            raise
        finally:
            gc.collect()  # a reused worker keeps no dataset of this job open (their readers' locks)
        seconds = time.perf_counter() - started
        print(f"== {job.name}: finished in {seconds:.1f} s ==", flush=True)
    return {"value": value, "seconds": seconds, "started_at": started_at}


def _last_line(log: Path, limit: int = 4096) -> str:
    """The last non-empty line of ``log`` (a progress bar's newest state, after its ``\\r``)."""
    try:
        with open(log, "rb") as f:
            f.seek(max(0, f.seek(0, os.SEEK_END) - limit))
            tail = f.read().decode(errors="replace")
    except OSError:
        return ""
    parts = [p.strip() for p in tail.replace("\r", "\n").split("\n")]
    return next((p for p in reversed(parts) if p), "")


class _Progress:
    """One line per running job. On a terminal the block is redrawn in place (each line the
    job's elapsed time and its log's newest line); elsewhere (a log file, a pipe) only
    starts, retries and ends are printed, one line each."""

    def __init__(self, out: TextIO):
        self.out = out
        self.live = out.isatty()
        self._drawn = 0

    def event(self, text: str) -> None:
        self._clear()
        print(text, file=self.out, flush=True)

    def draw(self, running: Mapping[str, tuple[float, Path]]) -> None:
        if not self.live:
            return
        self._clear()
        width = 120
        now = time.perf_counter()
        lines = [f"  {name} [{now - since:.0f} s] {_last_line(log) or 'waiting for a worker'}"[:width]
                 for name, (since, log) in running.items()]
        if lines:
            self.out.write("\n".join(lines) + "\n")
            self.out.flush()
        self._drawn = len(lines)

    def _clear(self) -> None:
        if self.live and self._drawn:
            self.out.write(f"\x1b[{self._drawn}F\x1b[J")  # up to the block's first line, clear to the end
            self._drawn = 0


def _failure(ray, err: BaseException) -> str:
    """A failed attempt in one line: the job's own exception, or how its worker died."""
    if isinstance(err, ray.exceptions.RayTaskError):
        cause = err.cause
        return f"{type(cause).__name__}: {cause}" if cause is not None else str(err).splitlines()[0]
    if isinstance(err, ray.exceptions.WorkerCrashedError | ray.exceptions.NodeDiedError):
        return "its worker process died (killed, or out of memory)"
    return f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"


class RayExecutor:
    """Runs a graph on Ray: each job as a task with its resources, as soon as the jobs it
    depends on have finished.

    Args:
        log_dir: where each job's output goes (``<log_dir>/<job name>.log``, appended over
            its attempts) and ``summary.json``, the table of how every job ended.
        address: ``None`` starts an embedded Ray on this machine (given ``num_cpus``, or all
            of them; :func:`init_ray`); ``"auto"`` joins the cluster this machine is part of;
            ``ray://HOST:PORT`` a remote one. A Ray already initialised in this process is
            used as it is.
        num_cpus: the embedded Ray's CPUs (``None``: the machine's).
        max_parallel: the most jobs running at once (``None``: as many as the resources
            allow; Ray queues the rest).
        retries: how many times a failed or killed job is run again before it fails for good.
        out: where the progress lines and the summary table go.
        poll_s: how often the progress lines are redrawn.

    ``run(graph, on_done=None)`` starts Ray if this process has none (and stops it after),
    runs the graph and returns ``{name: JobResult}`` in graph order; it raises nothing for
    failed jobs (:func:`raise_for_failures`). The settings are checked when the executor
    is made (:func:`check_ray_settings`), and Ray must be installed (:func:`import_ray`).

    Examples:
        >>> import tempfile
        >>> from vep_torchrl.jobs import RayExecutor
        >>> executor = RayExecutor(tempfile.mkdtemp(), num_cpus=2, max_parallel=2, retries=1)
        >>> executor.num_cpus, executor.max_parallel, executor.retries, executor.ray.__name__
        (2, 2, 1, 'ray')
        >>> RayExecutor(tempfile.mkdtemp(), retries=-1)
        Traceback (most recent call last):
        ...
        ValueError: ray.retries must be an integer >= 0, got -1.

        ``executor.run(graph)`` then starts an embedded Ray of two CPUs for the graph (seconds
        of start-up, so not run here; tests/test_jobs.py runs graphs on a real local Ray).
    """

    def __init__(self, log_dir: str | os.PathLike, *, address: str | None = None, num_cpus: int | None = None,
                 max_parallel: int | None = None, retries: int = 2, out: TextIO | None = None, poll_s: float = 1.0):
        check_ray_settings({"address": address, "num_cpus": num_cpus, "max_parallel": max_parallel, "retries": retries}, ())
        self.log_dir = Path(log_dir)
        self.address, self.num_cpus, self.max_parallel, self.retries = address, num_cpus, max_parallel, retries
        self.out = out if out is not None else sys.stdout
        self.poll_s = poll_s
        self.ray = import_ray()

    def run(self, graph: JobGraph, on_done: OnDone | None = None) -> dict[str, JobResult]:
        """Run every job that can run; returns how each ended, in graph order (also printed
        as a table and written to ``summary.json``). ``on_done`` is called here, in the
        driver, with each job that finished well as it does (in the order they finish).
        Raises nothing for failed jobs: the caller decides (:func:`raise_for_failures`)."""
        ray = self.ray
        started_here = not ray.is_initialized()
        if started_here:
            init_ray(self.address, self.num_cpus)
        try:
            self._check_feasible(graph)
            results = self._schedule(graph, on_done)
        finally:
            if started_here:
                ray.shutdown()
        ordered = {name: results[name] for name in graph.names}
        self.log_dir.mkdir(parents=True, exist_ok=True)
        (self.log_dir / "summary.json").write_text(strict_json([r.row() for r in ordered.values()], indent=2))
        print(summary_table(ordered), file=self.out, flush=True)
        return ordered

    def _check_feasible(self, graph: JobGraph) -> None:
        """Refuse a job that asks for more than the whole Ray cluster has (Ray would wait for
        it forever), naming the job, before any job starts."""
        total = self.ray.cluster_resources()
        for job in graph:
            for name, need, key in (("cpus", job.resources.cpus, "CPU"), ("gpus", job.resources.gpus, "GPU")):
                if need > total.get(key, 0):
                    raise ValueError(f"job {job.name} needs {need:g} {name}, and the Ray cluster has {total.get(key, 0):g}: "
                                     f"lower ray.resources, or add {name} to the cluster.")

    def _submit(self, remote, job: Job, attempt: int):
        r = job.resources
        options = {"num_cpus": r.cpus, "num_gpus": r.gpus, "max_retries": 0, "name": job.name}
        if r.memory_gb is not None:
            options["memory"] = int(r.memory_gb * 2**30)
        return remote.options(**options).remote(job, str(_log_path(self.log_dir, job.name)), attempt)

    def _schedule(self, graph: JobGraph, on_done: OnDone | None) -> dict[str, JobResult]:
        ray = self.ray
        remote = ray.remote(_run_in_worker)
        progress = _Progress(self.out)
        results: dict[str, JobResult] = {}
        attempts: dict[str, int] = {}
        running: dict[Any, tuple[str, float]] = {}  # object ref -> (job, when it was submitted)
        submitted: set[str] = set()
        finished: set[str] = set()
        while True:
            for name in graph.ready(finished, submitted):
                if self.max_parallel is not None and len(running) >= self.max_parallel:
                    break
                attempts[name] = attempts.get(name, 0) + 1
                running[self._submit(remote, graph[name], attempts[name])] = (name, time.perf_counter())
                submitted.add(name)
                progress.event(f"[ray] {name}: started (attempt {attempts[name]}), log {_log_path(self.log_dir, name)}")
            if not running:
                break
            done, _ = ray.wait(list(running), num_returns=1, timeout=self.poll_s)
            for ref in done:
                name, since = running.pop(ref)
                log = str(_log_path(self.log_dir, name))
                try:
                    out = ray.get(ref)
                except ray.exceptions.RayError as err:
                    reason = _failure(ray, err)
                    Path(log).parent.mkdir(parents=True, exist_ok=True)  # a worker lost before it began made none
                    with open(log, "a") as f:  # a killed worker could not say so itself
                        print(f"== {name}: attempt {attempts[name]} failed: {reason} ==", file=f)
                    if attempts[name] <= self.retries:
                        progress.event(f"[ray] {name}: attempt {attempts[name]} failed ({reason}); retrying")
                        submitted.discard(name)
                        continue
                    results[name] = JobResult(name, "failed", time.perf_counter() - since, None, attempts[name], log, reason)
                    progress.event(f"[ray] {name}: failed for good after {attempts[name]} attempt(s): {reason}; log {log}")
                    for dependant in graph.dependants(name):
                        if dependant not in results:
                            results[dependant] = JobResult(dependant, "skipped", error=f"{name} failed")
                    continue
                results[name] = JobResult(name, "ok", out["seconds"], out["started_at"], attempts[name], log, value=out["value"])
                finished.add(name)
                progress.event(f"[ray] {name}: done in {out['seconds']:.1f} s")
                if on_done is not None:
                    on_done(results[name])
            progress.draw({n: (s, _log_path(self.log_dir, n)) for n, s in running.values()})
        return results
