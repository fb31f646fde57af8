"""Append episodes to an offline dataset in chunks, each committed atomically.

On disk a dataset being written is a folder of chunks::

    PATH/chunks/chunk_000000/   a memmap TensorDict of whole episodes, plus chunk.json
    PATH/chunks/chunk_000001/   and manifest.json (every file's size and SHA-256)
    ...

A chunk is written to a hidden temporary folder and renamed into place, so a crash keeps
every finished chunk and loses only the one being written; ``resume=True`` continues after
the last finished chunk, after verifying every chunk against its manifest (a damaged one is
set aside in ``PATH/damaged_chunks/`` and its frames are written again). A chunk may carry a
key (``flush(key=...)``, e.g. a task and segment of a collection) so that a collector can
tell which ones to redo. ``close()`` consolidates the chunks, in name order, into
``PATH/data/`` (one flat memmap TensorDict, copied chunk by chunk so memory stays bounded;
episode ids renumbered in that order) and writes ``metadata.json``; only then is the
dataset loadable. The folder is locked while a writer has it open.

A writer writes only into a folder that is new or empty, or, with ``resume=True``, one
that holds a dataset (finished, or its chunks) and nothing else
(:func:`check_dataset_dir`); anything else is refused, naming what is there, before
anything is written. A folder path that is a symbolic link is followed, and the folder it
leads to must pass the same rule; a link inside the folder is refused, never written
through.
"""

from __future__ import annotations

import os
import shutil
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from ..files import file_kind, read_json
from ..locks import LOCK_FILE, FolderLock, claim, folder_entries, other_files
from .frames import as_tensor, frames_to_tensordict
from .memmap_io import MANIFEST, check_key, read_memmap, verify_manifest, write_memmap
from .schema import (
    EPISODE,
    METADATA_FILE,
    PIXELS,
    TASK,
    DatasetMetadata,
    TaskInfo,
    check_task_names,
)

__all__ = ["OfflineDatasetWriter", "check_dataset_dir", "claim_dataset_dir", "frames_to_tensordict"]  # frames_to_tensordict: from .frames

CHUNKS_DIR = "chunks"
DATA_DIR = "data"
CHUNK_INFO = "chunk.json"
DAMAGED_DIR = "damaged_chunks"
#: what ``vep collect`` writes beside the dataset
COLLECT_SUMMARY = "collect_summary.json"
#: everything a dataset folder of vep-torchrl's holds: its parts (``values``, and the
#: folders of a values swap, are named in ``vep_torchrl.data.dataset``) and the hidden
#: temporary names of writes a kill interrupted
DATASET_ENTRIES = frozenset((METADATA_FILE, DATA_DIR, "values", ".old_values", ".new_values", CHUNKS_DIR, DAMAGED_DIR,
                             COLLECT_SUMMARY))
#: the largest chunk.json read (a chunk records its counts and settings)
MAX_CHUNK_INFO_BYTES = 16 << 20


def _dataset_entry(name: str) -> bool:
    """Whether ``name`` is an entry of a dataset folder (or a temporary one a kill left)."""
    if name in DATASET_ENTRIES:
        return True
    if name.startswith(".tmp_"):  # write_memmap's temporary folders
        return name.removeprefix(".tmp_") in DATASET_ENTRIES
    if name.startswith(".") and name.endswith(".tmp"):  # write_atomic's temporary files
        return name[1:].split(".json.", 1)[0] + ".json" in DATASET_ENTRIES
    return False


def check_dataset_dir(path: str | os.PathLike, *, resume: bool) -> None:
    """Raise ``FileExistsError``, naming what is there, unless a dataset may be written to
    ``path``: a folder that does not exist or is empty, or, with ``resume``, one holding a
    dataset (``metadata.json`` or ``chunks/`` and only a dataset's entries, none of them a
    link). Without ``resume`` a folder holding committed chunks or a finished dataset is
    refused too. Reads only."""
    path = Path(path)
    if path.is_symlink() or (path.exists() and not path.is_dir()):
        kind = "a symbolic link" if path.is_symlink() else file_kind(path.stat().st_mode)
        raise FileExistsError(f"{path} is {kind}, not a folder: give the dataset a new or empty folder (nothing was changed).")
    entries = folder_entries(path)
    if not entries:
        return
    links = [e for e in entries if (path / e).is_symlink()]
    if links:
        raise FileExistsError(f"{path} holds the symbolic link(s) {', '.join(links[:4])}: a dataset's files are its own, never "
                              "links a write could follow out of the folder; remove them, or write into a new or empty folder "
                              "(nothing was changed).")
    other = [e for e in entries if not _dataset_entry(e)]
    if other or (METADATA_FILE not in entries and CHUNKS_DIR not in entries):
        what = other_files(other or entries)  # a dataset's names without its metadata or chunks are not a dataset
        raise FileExistsError(f"{path} holds {what}, not a vep-torchrl dataset: write the dataset into a new or empty folder "
                              "(nothing in it was changed).")
    if resume:
        return
    if METADATA_FILE in entries:
        raise FileExistsError(f"{path} already holds a finished dataset; choose another path or delete it.")
    chunks = [p for p in (path / CHUNKS_DIR).glob("chunk_*") if (p / CHUNK_INFO).exists()]
    if chunks:
        raise FileExistsError(f"{path} holds {len(chunks)} chunk(s) of an unfinished dataset; pass resume=True (vep collect "
                              "--resume) to continue it, or choose another folder (nothing was changed).")


def claim_dataset_dir(path: str | os.PathLike, *, resume: bool = False) -> FolderLock:
    """Lock ``path`` for a dataset writer once :func:`check_dataset_dir` allows it (the
    claim of run folders, :func:`vep_torchrl.locks.claim`): refused, nothing is made. A
    ``path`` that is a symbolic link is followed: the lock's ``folder`` is where it leads."""
    path = _real_folder(Path(path))
    return claim(path, "dataset path", lambda: check_dataset_dir(path, resume=resume))


def _real_folder(path: Path) -> Path:
    """``path``, or where it leads when it is a symbolic link (the rule applies there)."""
    return path.resolve() if path.is_symlink() else path


class OfflineDatasetWriter:
    """Appends whole episodes to a dataset, on disk in atomic chunks or in memory.

    Args:
        path: dataset folder; ``None`` keeps everything in memory.
        tasks: task names or :class:`TaskInfo` records, indexed by task id.
        chunk_frames: frames buffered before a chunk is committed.
        resume: continue a dataset whose writing was interrupted (its finished chunks
            are kept); without it, a folder that already holds chunks or data is an error.
        extra_metadata: stored under ``metadata.extra``.

    ``close()`` returns an instance of :attr:`dataset_type`, the
    :class:`~vep_torchrl.data.OfflineDataset` (which sets it: the dataset module builds
    datasets with writers, so the writer does not import it back).

    Examples:
        >>> import os
        >>> import tempfile
        >>> import torch
        >>> from vep_torchrl import OfflineDatasetWriter
        >>> pixels = torch.zeros(3, 1, 8, 8, dtype=torch.uint8)
        >>> folder = os.path.join(tempfile.mkdtemp(), "ds")
        >>> writer = OfflineDatasetWriter(folder, ["a", "b"], chunk_frames=100)
        >>> writer.add_episode(pixels, torch.tensor([0.0, 0.0, 1.0]))  # returns the episode's id
        0
        >>> writer.flush(key="first")  # committed atomically, as chunks/chunk_first
        >>> writer.committed_keys()
        {'first': 3}
        >>> writer.add_episode(pixels, torch.tensor([0.0, 1.0, 0.0]), task="b", terminated=False)
        1
        >>> writer.flush(key="second")
        >>> ds = writer.close()  # consolidates the chunks, in name order, into data/ and loads it
        >>> len(ds), ds.task_names, sorted(os.listdir(folder))
        (6, ['a', 'b'], ['data', 'metadata.json'])
        >>> ds.data["next", "truncated"].reshape(-1).tolist()
        [False, False, False, False, False, True]
        >>> with OfflineDatasetWriter(None, ["only"]) as writer:  # in memory
        ...     writer.add_frames(torch.zeros(4, 1, 8, 8, dtype=torch.uint8),
        ...                       torch.tensor([0.0, 1.0, 0.0, 1.0]),
        ...                       terminated=torch.tensor([False, True, False, True]))
        ...     ds = writer.close()
        >>> len(ds), ds.num_episodes, ds.path is None
        (4, 2, True)
    """

    #: the class ``close()`` returns (set by ``vep_torchrl.data.dataset``)
    dataset_type: type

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
        check_task_names([t.name for t in self.tasks])  # before any frame is collected
        self.path = _real_folder(Path(path)) if path is not None else None
        self.chunk_frames = chunk_frames
        self.extra_metadata = dict(extra_metadata or {})
        self._pending: list[TensorDict] = []
        self._pending_frames = 0
        self._memory_chunks: list[TensorDict] = []
        self._next_episode = 0
        self._info: dict[str, dict[str, Any]] = {}  # committed chunks on disk, by folder name
        self._frames = 0
        self._template: TensorDict | None = None
        self._closed = False
        self.finished = False  # True when resume=True found the dataset already finished
        if self.path is not None:
            self._open_folder(resume)

    # -- folder state ---------------------------------------------------------------
    @property
    def _chunk_root(self) -> Path:
        assert self.path is not None
        return self.path / CHUNKS_DIR

    def _open_folder(self, resume: bool) -> None:
        assert self.path is not None
        self._lock = claim_dataset_dir(self.path, resume=resume)  # refused: nothing is made
        finished = (self.path / METADATA_FILE).exists()
        try:
            if finished:  # resumed after close() wrote the metadata: only the chunks' removal was left
                # ... of the same request: another one must not pass for finished with this one's data
                metadata = DatasetMetadata.load(self.path)
                self._check_request(f"{self.path} holds a finished dataset, written", metadata.task_names, metadata.extra)
                self.finished = True
                shutil.rmtree(self._chunk_root, ignore_errors=True)
                return
            if resume and (self.path / DATA_DIR).is_dir() and self._finished_chunks():
                # stopped between consolidating the chunks and writing the metadata: the chunks
                # are still whole (they go only after the metadata), so consolidate again
                shutil.rmtree(self.path / DATA_DIR)
            self._open_chunks(resume)
        except BaseException:
            self._lock.give_back()
            raise

    def _open_chunks(self, resume: bool) -> None:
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
            info = read_json(chunk / CHUNK_INFO, what="chunk record", max_bytes=MAX_CHUNK_INFO_BYTES,
                             fix="delete this chunk folder to collect its frames again")
            if not isinstance(info, dict) or not {"tasks", "frames", "last_episode"} <= set(info):
                raise ValueError(f"{chunk / CHUNK_INFO} is not a chunk record vep-torchrl wrote (it needs tasks, frames and "
                                 "last_episode): delete this chunk folder to collect its frames again.")
            self._check_request(f"{chunk} was written", info["tasks"], info.get("extra_metadata", self.extra_metadata))
            damage = self._damage(chunk)
            if damage:
                aside = self.path / DAMAGED_DIR / chunk.name
                aside.parent.mkdir(exist_ok=True)
                shutil.rmtree(aside, ignore_errors=True)
                os.rename(chunk, aside)
                warnings.warn(f"{chunk} is damaged ({damage}); it is set aside in {aside} and its frames will be "
                              "written again.", stacklevel=4)
                continue
            self._info[chunk.name] = info
            self._next_episode = max(self._next_episode, info["last_episode"] + 1)
            self._frames += info["frames"]
        if self._info:
            self._template = read_memmap(self._chunk_root / min(self._info))[:0].clone()

    def _check_request(self, what: str, tasks: list[str], extra: Mapping[str, Any]) -> None:
        """Raise unless the folder's data (``what``: where it lies) was written for this
        writer's tasks and settings (``extra_metadata``: policy, seed, frames, ...). A writer
        given no settings (``OfflineDatasetWriter(path, tasks, resume=True).close()``,
        finishing a dataset) takes the folder's."""
        names = [t.name for t in self.tasks]
        if tasks != names:
            raise ValueError(f"{what} for tasks {tasks}, not {names}: resume with the same ones, or write a new dataset "
                             "(nothing was changed).")
        if not self.extra_metadata:
            self.extra_metadata = dict(extra)
        if extra != self.extra_metadata:
            changed = sorted(k for k in set(extra) | set(self.extra_metadata) if extra.get(k) != self.extra_metadata.get(k))
            detail = "; ".join(f"{k} was {extra.get(k)!r}, now {self.extra_metadata.get(k)!r}" for k in changed)
            raise ValueError(f"{what} with other settings ({detail}): resume with the same ones, or write a new dataset "
                             "(nothing was changed).")

    @staticmethod
    def _damage(chunk: Path) -> str | None:
        """Why ``chunk`` cannot be used (a missing, resized or altered file), or ``None``. A
        chunk written before manifests existed is checked by its files' sizes alone."""
        try:
            read_memmap(chunk)
        except (ValueError, RuntimeError) as err:
            return str(err)
        if not (chunk / MANIFEST).exists():
            return None
        problems = verify_manifest(chunk)
        return "; ".join(problems) if problems else None

    def _finished_chunks(self) -> list[Path]:
        root = self.path / CHUNKS_DIR if self.path is not None else None
        if root is None or not root.exists():
            return []
        return sorted(p for p in root.glob("chunk_*") if (p / CHUNK_INFO).exists())

    def committed_keys(self) -> dict[str, int]:
        """The keys of the committed chunks (see :meth:`flush`) and their frames."""
        return {info["key"]: info["frames"] for info in self._info.values() if info.get("key") is not None}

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
        for name, info in self._info.items():
            if "task_frames" in info:
                counts += torch.tensor(info["task_frames"])
            else:  # a chunk from before chunk.json counted them
                counts += torch.bincount(read_memmap(self._chunk_root / name)[TASK], minlength=len(self.tasks))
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
        ids = as_tensor("task", task).long()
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
        if self.finished:
            raise FileExistsError(f"{self.path} already holds a finished dataset; write a new one to add frames.")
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

    def flush(self, key: str | None = None) -> None:
        """Commit the pending episodes as one chunk.

        ``key`` names the chunk (``chunks/chunk_<key>``, consolidated in name order) for a
        writer whose caller regenerates chunks by key on resume; see :meth:`committed_keys`.
        """
        if not self._pending:
            return
        td = torch.cat(self._pending) if len(self._pending) > 1 else self._pending[0]
        if self.path is None:
            self._memory_chunks.append(td)
        else:
            if key is not None:
                name = f"chunk_{check_key(key)}"
                if name in self._info:
                    raise FileExistsError(f"{self._chunk_root / name} is already committed.")
            else:
                name = f"chunk_{len(self._info):06d}"
                while name in self._info or (self._chunk_root / name).exists():
                    name = f"chunk_{int(name[6:]) + 1:06d}"
            info = {
                "frames": td.numel(),
                "first_episode": int(td[EPISODE][0]),
                "last_episode": int(td[EPISODE][-1]),
                "tasks": [t.name for t in self.tasks],
                "task_frames": torch.bincount(td[TASK], minlength=len(self.tasks)).tolist(),
                "key": key,
                "extra_metadata": self.extra_metadata,
            }
            write_memmap([td], self._chunk_root / name, files={CHUNK_INFO: info})
            self._info[name] = info
        self._frames += td.numel()
        self._pending = []
        self._pending_frames = 0

    # -- finishing ------------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("this writer is closed; open a new one to write more.")

    def close(self):
        """Commit what is pending, consolidate the chunks and return the dataset."""
        self._check_open()
        if self.finished:
            self._closed = True
            self._lock.release()
            (self.path / LOCK_FILE).unlink(missing_ok=True)
            return self.dataset_type.load(self.path)
        self.flush()
        if self._template is None:
            raise ValueError("no frames were written; a dataset needs at least one episode.")
        frame_shape = tuple(self._template[PIXELS].shape[1:])
        if self.path is None:
            self._closed = True
            data = torch.cat(self._memory_chunks) if len(self._memory_chunks) > 1 else self._memory_chunks[0]
            return self.dataset_type(data, _metadata(self, frame_shape, self._next_episode))
        names = sorted(self._info)
        firsts, offsets = [self._info[n]["first_episode"] for n in names], [0]
        for n in names:
            offsets.append(offsets[-1] + self._info[n]["last_episode"] - self._info[n]["first_episode"] + 1)

        def renumber(i: int, part: TensorDict) -> TensorDict:
            # chunks redone on resume were numbered after the others: number them in order
            if firsts[i] == offsets[i]:
                return part
            part = part.clone(recurse=False)
            part.set(EPISODE, part.get(EPISODE) - firsts[i] + offsets[i])
            return part

        write_memmap([read_memmap(self._chunk_root / n) for n in names], self.path / DATA_DIR, adjust=renumber)
        _metadata(self, frame_shape, offsets[-1]).save(self.path)
        self._closed = True
        shutil.rmtree(self._chunk_root)
        self._lock.release()
        (self.path / LOCK_FILE).unlink(missing_ok=True)
        return self.dataset_type.load(self.path)

    def __enter__(self) -> OfflineDatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        # On an error the finished chunks stay on disk for resume=True.
        if exc_type is None and not self._closed:
            self.close()
        elif exc_type is not None:
            self._pending = []
            if self.path is not None:
                self._forget_unstarted()

    def _forget_unstarted(self) -> None:
        """After an error: a folder where nothing was committed (no chunk, no dataset) is
        given back as it was found (its empty ``chunks/``, the lock file, the folder if
        the writer made it), so that the same command starts afresh; committed chunks stay
        for ``resume=True``."""
        if not self._finished_chunks() and not (self.path / METADATA_FILE).exists() and self._chunk_root.is_dir() \
                and not self._chunk_root.is_symlink():
            shutil.rmtree(self._chunk_root, ignore_errors=True)
            self._lock.give_back()
        else:
            self._lock.release()


def _metadata(writer: OfflineDatasetWriter, frame_shape: tuple[int, ...], num_episodes: int) -> DatasetMetadata:
    return DatasetMetadata(
        tasks=writer.tasks,
        frame_shape=frame_shape,
        num_frames=writer._frames,
        num_episodes=num_episodes,
        extra=writer.extra_metadata,
    )
