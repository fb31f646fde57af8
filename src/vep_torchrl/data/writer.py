"""Append episodes to an offline dataset in chunks, each committed atomically.

On disk a dataset being written is a folder of chunks::

    PATH/chunks/chunk_000000/   a memmap TensorDict of whole episodes, plus chunk.json
    PATH/chunks/chunk_000001/
    ...

A chunk is written to a hidden temporary folder and renamed into place, so a crash keeps
every finished chunk and loses only the one being written; ``resume=True`` continues after
the last finished chunk. ``close()`` consolidates the chunks into ``PATH/data/`` (one flat
memmap TensorDict, copied chunk by chunk so memory stays bounded) and writes
``metadata.json``; only then is the dataset loadable.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from .schema import (
    DONE,
    EPISODE,
    METADATA_FILE,
    PIXELS,
    REWARD,
    STEP,
    TASK,
    TERMINATED,
    TRUNCATED,
    DatasetMetadata,
    TaskInfo,
)

__all__ = ["OfflineDatasetWriter", "frames_to_tensordict"]

CHUNKS_DIR = "chunks"
DATA_DIR = "data"
CHUNK_INFO = "chunk.json"


def _as_tensor(name: str, x: Any) -> torch.Tensor:
    if isinstance(x, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(x))
    if isinstance(x, torch.Tensor):
        return x
    return torch.as_tensor(x)


def _flag(name: str, x: Any, n: int) -> torch.Tensor:
    t = _as_tensor(name, x).reshape(-1)
    if t.numel() != n:
        raise ValueError(f"{name} has {t.numel()} entries for {n} frames.")
    return t.bool()


def frames_to_tensordict(
    pixels: Any,
    reward: Any,
    *,
    done: Any = None,
    terminated: Any = None,
    truncated: Any = None,
    task: int | Any = 0,
    episode_offset: int = 0,
    extra: Mapping[str, Any] | None = None,
    allow_open_end: bool = False,
) -> TensorDict:
    """Build the flat TensorDict of DESIGN.md section 2 from arrays of whole episodes.

    ``pixels`` is uint8 ``[N, C, H, W]`` (or ``[N, H, W]`` for one channel); episode ends
    come from ``done`` and/or ``terminated``/``truncated`` (``done = terminated | truncated``;
    with only ``done``, every end counts as terminated). Episode ids are numbered from
    ``episode_offset`` and steps from 0 within each episode.
    """
    px = _as_tensor("pixels", pixels)
    if px.dtype != torch.uint8:
        raise ValueError(
            f"pixels must be uint8 images, got {px.dtype}; convert them with "
            "(x * 255).round().clamp(0, 255).to(torch.uint8) if they are floats in [0, 1]."
        )
    if px.ndim == 3:
        px = px.unsqueeze(1)
    if px.ndim != 4:
        raise ValueError(
            f"pixels must have shape [N, C, H, W] (or [N, H, W]), got {tuple(px.shape)}."
        )
    n = px.shape[0]
    rew = _as_tensor("reward", reward).reshape(-1)
    if rew.numel() != n:
        raise ValueError(f"reward has {rew.numel()} entries for {n} frames of pixels.")
    if done is None and terminated is None and truncated is None:
        raise ValueError("give the episode ends: done, or terminated and/or truncated.")
    zeros = torch.zeros(n, dtype=torch.bool)
    term = _flag("terminated", terminated, n) if terminated is not None else None
    trunc = _flag("truncated", truncated, n) if truncated is not None else None
    if done is not None:
        d = _flag("done", done, n)
        if term is None and trunc is None:
            term, trunc = d, zeros
        elif term is None:
            term = d & ~trunc
        elif trunc is None:
            trunc = d & ~term
        if not torch.equal(d, term | trunc):
            i = int((d != (term | trunc)).nonzero()[0])
            raise ValueError(f"done differs from terminated | truncated at frame {i}.")
    else:
        term = term if term is not None else zeros
        trunc = trunc if trunc is not None else zeros
    d = term | trunc
    if n and not bool(d[-1]):
        if not allow_open_end:
            raise ValueError(
                f"the last frame ({n - 1}) does not end an episode. Pass whole episodes, or "
                "allow_open_end=True to mark the last one truncated there."
            )
        trunc = trunc.clone()
        trunc[-1] = True
        d = term | trunc
    ep = torch.cumsum(d, 0) - d.long()
    idx = torch.arange(n)
    is_start = torch.ones(n, dtype=torch.bool)
    is_start[1:] = d[:-1]
    step = idx - torch.cummax(torch.where(is_start, idx, 0), 0).values if n else idx
    if isinstance(task, int):
        task_t = torch.full((n,), task, dtype=torch.long)
    else:
        task_t = _as_tensor("task", task).reshape(-1).long()
        if task_t.numel() != n:
            raise ValueError(f"task has {task_t.numel()} entries for {n} frames.")
    td = TensorDict(
        {
            PIXELS: px,
            REWARD: rew.float().unsqueeze(-1),
            DONE: d.unsqueeze(-1),
            TERMINATED: term.unsqueeze(-1),
            TRUNCATED: trunc.unsqueeze(-1),
            EPISODE: ep + episode_offset,
            TASK: task_t,
            STEP: step,
        },
        batch_size=[n],
    )
    for key, value in (extra or {}).items():
        v = _as_tensor(key, value)
        if v.shape[:1] != (n,):
            raise ValueError(f"extra key {key!r} has shape {tuple(v.shape)}; it needs {n} rows.")
        td.set(key, v)
    return td


class OfflineDatasetWriter:
    """Appends whole episodes to a dataset, on disk in atomic chunks or in memory.

    Args:
        path: dataset folder; ``None`` keeps everything in memory.
        tasks: task names or :class:`TaskInfo` records, indexed by task id.
        chunk_frames: frames buffered before a chunk is committed.
        resume: continue a dataset whose writing was interrupted (its finished chunks
            are kept); without it, a folder that already holds chunks or data is an error.
        extra_metadata: stored under ``metadata.extra``.
    """

    def __init__(
        self,
        path: str | os.PathLike | None,
        tasks: Sequence[TaskInfo | str | dict],
        *,
        chunk_frames: int = 50_000,
        resume: bool = False,
        extra_metadata: Mapping[str, Any] | None = None,
    ):
        if not tasks:
            raise ValueError("a dataset needs at least one task name.")
        if chunk_frames < 1:
            raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}.")
        self.tasks = [TaskInfo.coerce(t) for t in tasks]
        names = [t.name for t in self.tasks]
        if len(set(names)) != len(names):
            raise ValueError(f"task names must be unique, got {names}.")
        self.path = Path(path) if path is not None else None
        self.chunk_frames = chunk_frames
        self.extra_metadata = dict(extra_metadata or {})
        self._pending: list[TensorDict] = []
        self._pending_frames = 0
        self._memory_chunks: list[TensorDict] = []
        self._next_episode = 0
        self._num_chunks = 0
        self._frames = 0
        self._template: TensorDict | None = None
        self._closed = False
        if self.path is not None:
            self._open_folder(resume)

    # -- folder state ---------------------------------------------------------------
    @property
    def _chunk_root(self) -> Path:
        assert self.path is not None
        return self.path / CHUNKS_DIR

    def _open_folder(self, resume: bool) -> None:
        assert self.path is not None
        if (self.path / METADATA_FILE).exists():
            raise FileExistsError(
                f"{self.path} already holds a finished dataset; choose another path or delete it."
            )
        chunks = self._finished_chunks()
        if chunks and not resume:
            raise FileExistsError(
                f"{self.path} holds {len(chunks)} chunk(s) of an unfinished dataset; pass "
                "resume=True to continue it, or delete the folder."
            )
        self._chunk_root.mkdir(parents=True, exist_ok=True)
        for stale in self._chunk_root.glob(".tmp_*"):
            shutil.rmtree(stale)  # a chunk that was being written when the writer died
        for chunk in chunks:
            info = json.loads((chunk / CHUNK_INFO).read_text())
            if info["tasks"] != [t.name for t in self.tasks]:
                raise ValueError(
                    f"{chunk} was written for tasks {info['tasks']}, not {[t.name for t in self.tasks]}."
                )
            self._next_episode = max(self._next_episode, info["last_episode"] + 1)
            self._frames += info["frames"]
        self._num_chunks = len(chunks)
        if chunks:
            self._template = TensorDict.load_memmap(chunks[0])[:0].clone()

    def _finished_chunks(self) -> list[Path]:
        root = self.path / CHUNKS_DIR if self.path is not None else None
        if root is None or not root.exists():
            return []
        return sorted(p for p in root.glob("chunk_*") if (p / CHUNK_INFO).exists())

    @property
    def num_frames(self) -> int:
        """Frames written so far, committed or pending."""
        return self._frames + self._pending_frames

    @property
    def num_episodes(self) -> int:
        return self._next_episode

    def committed_frames_per_task(self) -> list[int]:
        """Frames of each task in the committed chunks (what a resumed writer starts from)."""
        counts = torch.zeros(len(self.tasks), dtype=torch.int64)
        for chunk in self._finished_chunks():
            counts += torch.bincount(TensorDict.load_memmap(chunk)[TASK], minlength=len(self.tasks))
        for td in self._memory_chunks:
            counts += torch.bincount(td[TASK], minlength=len(self.tasks))
        return counts.tolist()

    # -- appending ------------------------------------------------------------------
    def _task_id(self, task: int | str | Any) -> int | torch.Tensor:
        """A task id (from an id or a name), or an ``[N]`` tensor of ids, range-checked."""
        names = [t.name for t in self.tasks]
        if isinstance(task, str):
            if task not in names:
                raise ValueError(f"unknown task {task!r}; this dataset has {names}.")
            return names.index(task)
        ids = _as_tensor("task", task).long()
        if ids.numel() and (int(ids.min()) < 0 or int(ids.max()) >= len(names)):
            raise ValueError(
                f"task ids span {int(ids.min())}..{int(ids.max())} but this dataset has "
                f"{len(names)} task(s): {names}."
            )
        return int(ids) if ids.ndim == 0 else ids

    def add_frames(
        self,
        pixels: Any,
        reward: Any,
        *,
        done: Any = None,
        terminated: Any = None,
        truncated: Any = None,
        task: int | str | Any = 0,
        extra: Mapping[str, Any] | None = None,
        allow_open_end: bool = False,
    ) -> None:
        """Append a block of whole episodes (its last frame must end an episode).

        ``task`` is a task id or name for the whole block, or an ``[N]`` array of ids.
        """
        self._check_open()
        td = frames_to_tensordict(
            pixels,
            reward,
            done=done,
            terminated=terminated,
            truncated=truncated,
            task=self._task_id(task),
            episode_offset=self._next_episode,
            extra=extra,
            allow_open_end=allow_open_end,
        )
        if td.numel() == 0:
            return
        self._check_schema(td)
        self._next_episode = int(td[EPISODE][-1]) + 1
        self._pending.append(td)
        self._pending_frames += td.numel()
        if self._pending_frames >= self.chunk_frames:
            self.flush()

    def add_episode(
        self,
        pixels: Any,
        reward: Any,
        *,
        task: int | str = 0,
        terminated: bool = True,
        extra: Mapping[str, Any] | None = None,
    ) -> int:
        """Append one episode; ``terminated=False`` marks it truncated. Returns its id."""
        n = len(reward)
        if n == 0:
            raise ValueError("an episode needs at least one frame.")
        end = torch.zeros(n, dtype=torch.bool)
        end[-1] = True
        episode = self._next_episode
        self.add_frames(
            pixels,
            reward,
            terminated=end if terminated else torch.zeros(n, dtype=torch.bool),
            truncated=torch.zeros(n, dtype=torch.bool) if terminated else end,
            task=task,
            extra=extra,
        )
        return episode

    def _check_schema(self, td: TensorDict) -> None:
        if self._template is None:
            self._template = td[:0].clone()
            return
        want = {k: (v.dtype, v.shape[1:]) for k, v in self._template.items(True, True)}
        got = {k: (v.dtype, v.shape[1:]) for k, v in td.items(True, True)}
        if want != got:
            diff = sorted(
                f"{k}: {want.get(k)} vs {got.get(k)}"
                for k in set(want) | set(got)
                if want.get(k) != got.get(k)
            )
            raise ValueError(
                "these frames do not match the dataset's keys, dtypes and shapes "
                f"(dataset vs new): {diff}."
            )

    def flush(self) -> None:
        """Commit the pending episodes as one chunk."""
        if not self._pending:
            return
        td = torch.cat(self._pending) if len(self._pending) > 1 else self._pending[0]
        if self.path is None:
            self._memory_chunks.append(td)
        else:
            name = f"chunk_{self._num_chunks:06d}"
            tmp = self._chunk_root / f".tmp_{name}"
            if tmp.exists():
                shutil.rmtree(tmp)
            # copy_existing: frames may still be views of a source memmap (importers)
            td.memmap(tmp, num_threads=0, copy_existing=True)
            info = {
                "frames": td.numel(),
                "first_episode": int(td[EPISODE][0]),
                "last_episode": int(td[EPISODE][-1]),
                "tasks": [t.name for t in self.tasks],
            }
            (tmp / CHUNK_INFO).write_text(json.dumps(info))
            os.rename(tmp, self._chunk_root / name)
        self._num_chunks += 1
        self._frames += td.numel()
        self._pending = []
        self._pending_frames = 0

    # -- finishing ------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this writer is closed; open a new one to write more.")

    def close(self):
        """Commit what is pending, consolidate the chunks and return the dataset."""
        from .dataset import OfflineDataset

        self._check_open()
        self.flush()
        if self._template is None:
            raise ValueError("no frames were written; a dataset needs at least one episode.")
        frame_shape = tuple(self._template[PIXELS].shape[1:])
        metadata = DatasetMetadata(
            tasks=self.tasks,
            frame_shape=frame_shape,
            num_frames=self._frames,
            num_episodes=self._next_episode,
            extra=self.extra_metadata,
        )
        self._closed = True
        if self.path is None:
            data = torch.cat(self._memory_chunks) if len(self._memory_chunks) > 1 else self._memory_chunks[0]
            return OfflineDataset(data, metadata)
        chunks = self._finished_chunks()
        data_dir = self.path / DATA_DIR
        copy_into_memmap([TensorDict.load_memmap(c) for c in chunks], data_dir)
        metadata.save(self.path)
        shutil.rmtree(self._chunk_root)
        return OfflineDataset.load(self.path)

    def __enter__(self) -> OfflineDatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an error the finished chunks stay on disk for resume=True.
        if exc_type is None and not self._closed:
            self.close()
        elif exc_type is not None:
            self._pending = []


def copy_into_memmap(parts: Sequence[TensorDict], directory: Path) -> TensorDict:
    """Concatenate ``parts`` into one memmap TensorDict at ``directory``, part by part.

    Written to a temporary sibling and renamed, so ``directory`` appears complete or not at all.
    """
    if directory.exists():
        raise FileExistsError(f"{directory} already exists.")
    tmp = directory.with_name(f".tmp_{directory.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    total = sum(p.numel() for p in parts)
    out = parts[0][:1].expand(total).memmap_like(tmp, num_threads=0)
    start = 0
    for p in parts:
        out[start : start + p.numel()] = p
        start += p.numel()
    del out
    os.rename(tmp, directory)
    return TensorDict.load_memmap(directory)
