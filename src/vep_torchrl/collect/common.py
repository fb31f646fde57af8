"""What every collector shares: episodes played in worker processes, and a dataset filled
task by task in seeded segments, one atomically committed chunk each (so a resumed
collection redoes exactly the missing or damaged segments)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import torch
from tqdm import tqdm

from ..data.schema import TaskInfo
from ..data.writer import OfflineDatasetWriter

__all__ = ["BY_SEGMENT", "collect_tasks", "episodes_from_workers", "fill_tasks"]


def _worker(produce, kwargs: dict[str, Any], queue, stop) -> None:
    """A collection process: ``produce(**kwargs)``'s episodes onto ``queue`` until ``stop``
    is set (or the parent terminates it); errors go onto the queue too."""
    try:
        for episode in produce(**kwargs):
            if stop.is_set():
                return
            queue.put(episode)
    except Exception as err:  # the parent re-raises it with the task's name
        queue.put(("error", f"{type(err).__name__}: {err}"))


def episodes_from_workers(produce, task: str, per_worker: list[dict[str, Any]]) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
    """Episodes of ``produce(**kwargs)`` from one spawned process per entry of
    ``per_worker``, in the order they finish; the workers stop when the consumer closes
    this generator.

    Args:
        produce: an endless episode generator function, called as ``produce(**kwargs)`` in
            each worker; it is pickled, so it must be importable (a module-level function).
        task: the task's name, for error messages.
        per_worker: the keyword arguments of each worker's ``produce`` (one process each).

    Returns:
        a generator of the workers' episodes; a worker's error is raised here as a
        ``RuntimeError`` naming the task.

    Examples:
        >>> import itertools
        >>> from vep_torchrl.collect import episodes_from_workers
        >>> # any importable generator function of tuples will do; a collector passes play_episodes
        >>> per_worker = [{"object": (0, [1.0], True), "times": 2}]  # one process
        >>> stream = episodes_from_workers(itertools.repeat, "demo", per_worker)
        >>> list(itertools.islice(stream, 2))
        [(0, [1.0], True), (0, [1.0], True)]
        >>> stream.close()  # stops the worker process
    """
    import torch.multiprocessing as mp

    ctx = mp.get_context("spawn")  # ale-py runs threads: never fork it
    queue, stop = ctx.Queue(), ctx.Event()
    procs = [ctx.Process(target=_worker, args=(produce, kwargs, queue, stop), daemon=True) for kwargs in per_worker]
    for proc in procs:
        proc.start()
    try:
        while True:
            try:
                item = queue.get(timeout=5.0)
            except Exception:  # queue.Empty: check that the workers are alive
                if not any(p.is_alive() for p in procs):
                    raise RuntimeError(f"every collection worker for {task} exited without an episode.") from None
                continue
            if isinstance(item[0], str):
                raise RuntimeError(f"a collection worker for {task} failed: {item[1]}")
            yield item
    finally:
        # the workers hold nothing worth waiting for: only unfinished or unwanted episodes
        stop.set()
        for proc in procs:
            proc.terminate()
            proc.join()


#: the collectors commit their chunks themselves, one per segment (see :func:`fill_tasks`)
BY_SEGMENT = 1 << 62


def fill_tasks(writer: OfflineDatasetWriter, frames_per_task: int, segment_frames: int, episodes) -> None:
    """Write whole episodes of every task until it holds ``frames_per_task`` frames.

    A task is written in segments of about ``segment_frames`` frames: segment ``j`` of task
    ``t`` is the first episodes of ``episodes(t, j)`` (a fresh stream seeded by ``j``,
    ``(pixels, rewards, terminated)``) that reach the segment's frames, committed as the
    chunk keyed ``t<t>_s<j>``. An episode may carry a fourth item, a mapping of further
    per-frame keys (``{"state": [T, ...]}``: the simulator state beside the frames). A
    resumed run redoes exactly the segments that are not committed (never written, or set
    aside as damaged), so with one worker the same seed gives the same dataset, byte for
    byte, interrupted or not.

    Args:
        writer: the open dataset writer (on disk, for keyed chunks), one task per ``writer.tasks``.
        frames_per_task: the frames each task must reach (whole episodes: it may exceed it).
        segment_frames: the frames of each segment (chunk).
        episodes: ``episodes(task, segment)``, a generator of episodes for that segment.

    Examples:
        >>> import os
        >>> import tempfile
        >>> import torch
        >>> from vep_torchrl import OfflineDatasetWriter
        >>> from vep_torchrl.collect import fill_tasks
        >>> def episodes(task, segment):  # a fresh, seeded stream per segment
        ...     gen = torch.Generator().manual_seed(100 * task + segment)
        ...     while True:
        ...         length = int(torch.randint(2, 5, (1,), generator=gen))
        ...         rewards = torch.zeros(length)
        ...         rewards[-1] = 1.0
        ...         yield torch.full((length, 1, 8, 8), task, dtype=torch.uint8), rewards, True
        >>> writer = OfflineDatasetWriter(os.path.join(tempfile.mkdtemp(), "ds"), ["a", "b"])
        >>> fill_tasks(writer, 10, 6, episodes)
        >>> writer.committed_keys()  # frames of each segment of each task
        {'t0000_s000000': 6, 't0000_s000001': 7, 't0001_s000000': 6, 't0001_s000001': 5}
        >>> ds = writer.close()
        >>> torch.bincount(ds.data["task"]).tolist(), ds.validate()
        ([13, 11], [])
    """
    if writer.finished:  # resumed after the dataset was closed: nothing left to collect
        return
    done = writer.committed_keys()
    if sum(writer.committed_frames_per_task()) != sum(done.values()):
        # chunks without a segment key: a collection begun before segments, whose chunks
        # this run could neither redo nor count
        raise ValueError(f"{writer.path} holds chunks of a collection begun by an older vep-torchrl (without segment "
                         "keys): finish it with that version, or collect into a new folder.")
    n = len(writer.tasks)
    bar = tqdm(total=frames_per_task * n, initial=min(sum(done.values()), frames_per_task * n), desc="collect", unit="frame")
    for task in range(n):
        written, segment = 0, 0
        while written < frames_per_task:
            key = f"t{task:04d}_s{segment:06d}"
            if key in done:
                written += done[key]
            else:
                want, got = min(segment_frames, frames_per_task - written), 0
                source = episodes(task, segment)
                for pixels, rewards, terminated, *extra in source:
                    writer.add_episode(pixels, rewards, task=task, terminated=terminated, extra=extra[0] if extra else None)
                    got += len(rewards)
                    bar.update(len(rewards))
                    if got >= want:
                        break
                source.close()
                writer.flush(key=key)
                written += got
            segment += 1
    bar.close()


def collect_tasks(path: str, names: list[str], frames_per_task: int, produce, *, env: str, benchmark: str, policy: dict[str, Any],
                   env_kwargs: dict[str, Any], workers: int, chunk_frames: int, seed: int, resume: bool) -> OfflineDatasetWriter:
    """One dataset task per name, filled with ``produce(name, policy, env_kwargs, seed)``'s
    episodes (in ``workers`` processes, each from its own seed), and closed.

    Args:
        path: the new dataset folder.
        names: the task names.
        frames_per_task: the frames of each task (whole episodes: it may exceed it).
        produce: ``produce(task=..., policy=..., env_kwargs=..., seed=...)``, an endless
            generator of ``(pixels, rewards, terminated[, extra])`` episodes; ``seed`` is
            ``[seed, task, segment]`` (and the worker's number with ``workers > 1``, which
            needs an importable ``produce``).
        env: the environment's name, recorded in each :class:`TaskInfo`.
        benchmark: the benchmark's name, recorded in the metadata.
        policy: the behaviour policy's spec, passed to ``produce`` and recorded.
        env_kwargs: the environment's settings, passed to ``produce`` and recorded.
        workers: collection processes per task.
        chunk_frames: the frames of each seeded segment, one committed chunk each.
        seed: the collection's seed.
        resume: continue an interrupted collection at ``path``.

    Returns:
        the closed :class:`OfflineDatasetWriter`.

    Examples:
        >>> import os
        >>> import tempfile
        >>> import torch
        >>> from vep_torchrl import OfflineDataset
        >>> from vep_torchrl.collect import collect_tasks
        >>> def produce(task, policy, env_kwargs, seed):
        ...     length = env_kwargs["length"]
        ...     while True:
        ...         rewards = torch.zeros(length)
        ...         rewards[-1] = 1.0
        ...         yield torch.zeros(length, 1, 8, 8, dtype=torch.uint8), rewards, True
        >>> path = os.path.join(tempfile.mkdtemp(), "ds")
        >>> writer = collect_tasks(path, ["a", "b"], 10, produce, env="Demo", benchmark="demo",
        ...                        policy={"kind": "demo"}, env_kwargs={"length": 4}, workers=1,
        ...                        chunk_frames=8, seed=0, resume=False)
        >>> ds = OfflineDataset.load(path)
        >>> # 3 episodes of 4 frames per task: 2 fill the first segment, 1 the second
        >>> len(ds), ds.num_episodes, ds.metadata.extra["benchmark"], ds.validate()
        (24, 6, 'demo', [])
        >>> ds.metadata.tasks[0].env
        "Demo('a', **{'length': 4})"
    """
    tasks = [TaskInfo(name=n, env=f"{env}({n!r}, **{env_kwargs!r})", behaviour_policy=repr(policy), seed=seed) for n in names]
    writer = OfflineDatasetWriter(
        path, tasks, chunk_frames=BY_SEGMENT, resume=resume,
        extra_metadata={"collector": "vep collect", "benchmark": benchmark, "policy": policy, "env_kwargs": env_kwargs,
                        "frames_per_task": frames_per_task, "workers": workers, "seed": seed, "chunk_frames": chunk_frames},
    )

    def episodes(task: int, segment: int) -> Iterator[tuple[torch.Tensor, torch.Tensor, bool]]:
        kwargs = {"task": names[task], "policy": policy, "env_kwargs": env_kwargs, "seed": [seed, task, segment]}
        if workers == 1:
            return produce(**kwargs)
        return episodes_from_workers(produce, names[task], [{**kwargs, "seed": [*kwargs["seed"], k]} for k in range(workers)])

    with writer:  # closed when full; on an error the lock is released and the committed chunks stay
        fill_tasks(writer, frames_per_task, chunk_frames, episodes)
    return writer
