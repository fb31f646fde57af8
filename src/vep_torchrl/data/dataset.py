"""The offline dataset VEP pretrains from (docs/design.md, The dataset contract).

One flat, time-ordered TensorDict, one row per frame, stored with ``TensorDict.memmap`` and
read through a TorchRL ``TensorStorage``. On disk::

    PATH/metadata.json   task names and sources, frame shape, counts, versions
    PATH/data/           the frames: pixels, ("next", reward/done/terminated/truncated),
                         episode, task, step and optional extras (memmap TensorDict)
    PATH/values/         "mc_value" and config.json, written by ``add_values``

Raw frames are never rewritten; values live in their own folder so that recomputing them
(another gamma, another mode) replaces that folder atomically and leaves the frames alone.
Values are written under the dataset's lock, and a reader sees the old values or the new
ones whole, never a mix or none (:meth:`OfflineDataset._write_values`). A loaded dataset
knows the :attr:`~OfflineDataset.fingerprint` of the frames and values it mapped, which runs
record so that a resume on other values is refused (:func:`check_fingerprint`).

Sampled frames are read from the files with positional reads (:class:`DatasetStorage`,
:func:`read_rows`), not through the memory map: a page fault on a map reads the kernel's
whole read-around window (``read_ahead_kb``, 128 KiB to 8 MiB) around each 7 KB frame and
keeps it mapped, so that the run's resident set grows to the whole dataset and a dataset
larger than the page cache is read hundreds of times over; a read fetches the frame and
maps nothing (docs/design.md, Performance targets).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import weakref
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import (
    ImmutableDatasetWriter,
    RandomSampler,
    TensorDictReplayBuffer,
)

from ..errors import DatasetError
from ..files import BadFileError, file_kind, read_bytes_bounded, read_json
from ..locks import LOCK_FILE, FolderLock, exclusive_over_readers, hold_shared
from .memmap_io import MANIFEST, check_inside, read_memmap, verify_manifest, write_memmap
from .rows import DatasetStorage, read_rows
from .schema import EPISODE, METADATA_FILE, PIXELS, TASK, VALUE, DatasetMetadata, TaskInfo
from .values import MonteCarloValue
from .writer import CHUNKS_DIR, DATA_DIR, OfflineDatasetWriter, claim_dataset_dir

__all__ = ["DatasetStorage", "OfflineDataset", "check_fingerprint", "read_rows"]

VALUES_DIR = "values"
VALUES_CONFIG = "config.json"
#: where the values being replaced wait, between the two renames of a swap
OLD_VALUES_DIR = f".old_{VALUES_DIR}"


def _manifest_digest(folder: Path) -> str | None:
    """The SHA-256 of ``folder``'s manifest (which holds every file's SHA-256): one string
    that changes whenever a byte of the folder does; ``None`` for a folder from before
    manifests."""
    try:
        return hashlib.sha256(read_bytes_bounded(folder / MANIFEST, what="manifest")).hexdigest()
    except FileNotFoundError:
        return None
    except BadFileError as err:
        raise DatasetError(str(err)) from None


def check_fingerprint(before: Mapping[str, Any] | None, now: Mapping[str, Any] | None, what: str, fix: str) -> None:
    """Raise ``ValueError`` when a dataset's fingerprint (:attr:`OfflineDataset.fingerprint`)
    differs from the one ``what`` recorded, naming both the values' and the frames'
    fingerprints, then and now (12 hex digits of each); a side that is unknown (``None``:
    no record, or a folder without a manifest) is not compared."""
    if not before or not now:
        return
    changed = [k for k in ("values", "frames") if before.get(k) and now.get(k) != before.get(k)]
    if changed:
        detail = "; ".join(f"{k} fingerprint was {str(before.get(k))[:12]}, now {str(now.get(k))[:12]}" if k in changed
                           else f"{k} fingerprint {str(now.get(k))[:12]}, unchanged" for k in ("values", "frames"))
        raise ValueError(f"{what}: the dataset changed since ({detail}): {fix}.")


class OfflineDataset:
    """A multi-task dataset of frames and sparse rewards, without actions.

    Build one with :meth:`from_arrays`, :meth:`from_episodes` or an
    :class:`OfflineDatasetWriter`, load one with :meth:`load` (memory-mapped: the pixels are
    not read into RAM), combine several with :meth:`concat`, add Monte Carlo values with
    :meth:`add_values` and sample it through :meth:`as_replay_buffer`.

    Args:
        data: the frames, a flat ``[N]`` TensorDict of the dataset contract (``"pixels"``,
            ``("next", "reward" | "done" | "terminated" | "truncated")``, ``"episode"``,
            ``"task"``, ``"step"``, optionally ``"mc_value"`` and extras).
        metadata: its :class:`DatasetMetadata`.
        path: the folder it was loaded from (``None``: in memory).
        value_config: the settings its ``"mc_value"`` was computed with
            (:meth:`MonteCarloValue.config`), ``None`` without values.

    Examples:
        >>> import os
        >>> import tempfile
        >>> import torch
        >>> from vep_torchrl import OfflineDataset
        >>> episodes = [
        ...     {"pixels": torch.zeros(3, 1, 8, 8, dtype=torch.uint8),
        ...      "reward": torch.tensor([0.0, 0.0, 1.0])},
        ...     {"pixels": torch.full((2, 1, 8, 8), 255, dtype=torch.uint8),
        ...      "reward": torch.tensor([0.0, 1.0]), "task": "b"},
        ... ]
        >>> ds = OfflineDataset.from_episodes(episodes, tasks=["a", "b"])
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape
        (5, 2, ['a', 'b'], (1, 8, 8))
        >>> ds.data["episode"].tolist(), ds.data["step"].tolist(), ds.data["task"].tolist()
        ([0, 0, 0, 1, 1], [0, 1, 2, 0, 1], [0, 0, 0, 1, 1])
        >>> ds = ds.add_values(gamma=0.5)  # returns the dataset itself
        >>> ds.data["mc_value"].tolist()  # Eq. 3: 0.5 ** (steps to the reward)
        [0.25, 0.5, 1.0, 0.5, 1.0]
        >>> ds.validate()
        []
        >>> buffer = ds.as_replay_buffer(batch_size=4, generator=torch.Generator().manual_seed(0))
        >>> buffer.sample()["pixels"].shape
        torch.Size([4, 1, 8, 8])
        >>> folder = os.path.join(tempfile.mkdtemp(), "ds")
        >>> _ = ds.save(folder)
        >>> loaded = OfflineDataset.load(folder)  # memory-mapped
        >>> torch.equal(loaded.data["mc_value"], ds.data["mc_value"]), loaded.value_config["gamma"]
        (True, 0.5)
        >>> loaded.verify()  # every file matches its manifest
        []
        >>> both = OfflineDataset.concat([ds, loaded])  # tasks of the same name merge
        >>> len(both), both.num_episodes, both.task_names, both.has_values
        (10, 4, ['a', 'b'], False)
    """

    def __init__(
        self,
        data: TensorDictBase,
        metadata: DatasetMetadata,
        path: str | os.PathLike | None = None,
        value_config: Mapping[str, Any] | None = None,
    ):
        if data.batch_dims != 1:
            raise ValueError(f"dataset tensors must be flat [N], got batch size {tuple(data.batch_size)}.")
        self.data = data
        self.metadata = metadata
        self.path = Path(path) if path is not None else None
        self.value_config = dict(value_config) if value_config is not None else None
        #: ``{"frames": ..., "values": ...}``: the SHA-256 of the manifests of the frames and
        #: values this dataset holds (set by :meth:`load` and :meth:`add_values`; ``None``
        #: in memory or for folders from before manifests)
        self.fingerprint: dict[str, str | None] | None = None

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        pixels: Any,
        reward: Any,
        *,
        done: Any = None,
        terminated: Any = None,
        truncated: Any = None,
        task: int | Any = 0,
        tasks: Sequence[TaskInfo | str | dict] = ("task_0",),
        extra: Mapping[str, Any] | None = None,
        allow_open_end: bool = False,
        path: str | os.PathLike | None = None,
    ) -> OfflineDataset:
        """A dataset from numpy/torch arrays of whole episodes, in time order.

        ``task`` is one task id for all frames or an ``[N]`` array of ids into ``tasks``.
        With ``path`` the dataset is written there and returned memory-mapped.
        """
        writer = OfflineDatasetWriter(path, tasks, chunk_frames=1 << 62)
        with writer:  # on an error the lock is released and the committed chunks stay
            writer.add_frames(
                pixels, reward, done=done, terminated=terminated, truncated=truncated,
                task=task, extra=extra, allow_open_end=allow_open_end,
            )
            return writer.close()

    @classmethod
    def from_episodes(
        cls,
        episodes: Iterable[Mapping[str, Any]],
        *,
        tasks: Sequence[TaskInfo | str | dict] = ("task_0",),
        path: str | os.PathLike | None = None,
        chunk_frames: int = 50_000,
    ) -> OfflineDataset:
        """A dataset from an iterator of episodes, appended in chunks.

        Each episode is a mapping with ``"pixels"`` (uint8 ``[T, C, H, W]``), ``"reward"``
        (``[T]``) and optionally ``"task"`` (id or name, default 0), ``"terminated"``
        (bool, default ``True``; ``False`` marks a truncated episode) and ``"extra"``.
        """
        writer = OfflineDatasetWriter(path, tasks, chunk_frames=chunk_frames)
        with writer:  # on an error the lock is released and the committed chunks stay
            for i, ep in enumerate(episodes):
                missing = {"pixels", "reward"} - set(ep)
                if missing:
                    raise ValueError(f"episode {i} lacks {sorted(missing)}; it has {sorted(ep)}.")
                writer.add_episode(
                    ep["pixels"],
                    ep["reward"],
                    task=ep.get("task", 0),
                    terminated=bool(ep.get("terminated", True)),
                    extra=ep.get("extra"),
                )
            return writer.close()

    @classmethod
    def load(cls, path: str | os.PathLike) -> OfflineDataset:
        """Open a dataset folder memory-mapped (pixels stay on disk until indexed).

        Nothing in the folder is executed or written: entries that are not tensors, files
        whose size differs from their metadata and links leaving the folder are refused
        (:func:`~vep_torchrl.data.memmap_io.read_memmap`); :meth:`verify` also checks the
        files' checksums.
        """
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no dataset at {path}.")
        if not path.is_dir():
            raise NotADirectoryError(f"{path} is {file_kind(path.stat().st_mode)}, not a dataset folder: give the folder "
                                     "that vep collect, vep toy or vep import wrote.")
        if not (path / METADATA_FILE).exists() and (path / CHUNKS_DIR).exists():
            raise ValueError(
                f"{path} is an unfinished dataset (chunks only). Finish it with "
                f"OfflineDatasetWriter({str(path)!r}, tasks, resume=True).close()."
            )
        check_inside(path / METADATA_FILE, path)
        # a shared lock on metadata.json (opened read-only) for as long as the dataset lives:
        # vep values in another process is refused meanwhile, instead of swapping values under it
        release = hold_shared(path / METADATA_FILE)
        try:
            dataset = cls._open(path)
        except BaseException:
            if release is not None:
                release()
            raise
        if release is not None:
            weakref.finalize(dataset, release)
        return dataset

    @classmethod
    def _open(cls, path: Path) -> OfflineDataset:
        metadata = DatasetMetadata.load(path)
        data_dir = path / DATA_DIR
        if not (data_dir / "meta.json").exists():
            raise DatasetError(f"{data_dir} is missing: the dataset's frames are gone.")
        data = read_memmap(data_dir, root=path)
        if data.numel() != metadata.num_frames:
            raise DatasetError(f"{data_dir} holds {data.numel()} frames where {path / METADATA_FILE} says "
                               f"{metadata.num_frames}; the dataset is damaged.")
        value_config, values_digest = None, None
        for _ in range(3):  # a swap between reading the manifest and mapping the folder: read them again
            values_dir = path / VALUES_DIR
            if not values_dir.exists() and (path / OLD_VALUES_DIR).exists():
                values_dir = path / OLD_VALUES_DIR  # mid-swap (or killed there): the old values are the current ones
            if not values_dir.exists():
                break
            try:
                values_digest = _manifest_digest(values_dir)
                values = read_memmap(values_dir, root=path)
                try:
                    value_config = read_json(check_inside(values_dir / VALUES_CONFIG, path), what="values config",
                                             fix="recompute the values with `vep values`")
                except BadFileError as err:
                    raise DatasetError(str(err)) from None
                if not isinstance(value_config, dict):
                    raise DatasetError(f"{values_dir / VALUES_CONFIG} holds a JSON {type(value_config).__name__}, not the "
                                       "values' settings: recompute the values with `vep values`.")
            except (DatasetError, FileNotFoundError):
                if values_dir.exists():
                    raise
                continue  # renamed away as it was read
            if _manifest_digest(values_dir) == values_digest:
                break
        else:
            raise DatasetError(f"{path / VALUES_DIR} kept changing while it was read: wait for `vep values` to finish.")
        if value_config is not None:
            if values.batch_size != data.batch_size:
                raise DatasetError(
                    f"{values_dir} holds {values.numel()} values for {data.numel()} frames; "
                    "recompute them with add_values()."
                )
            data.update(values)
        dataset = cls(data, metadata, path=path, value_config=value_config)
        dataset.fingerprint = {"frames": _manifest_digest(data_dir), "values": values_digest}
        return dataset

    def check_other_than(self, source: OfflineDataset, what: str) -> OfflineDataset:
        """Raise ``ValueError`` when this dataset is ``source`` (the same folder, or a copy
        of its frames: the same frames fingerprint): what ``what`` (``"probe.unseen"``)
        needs is another dataset. Returns this dataset."""
        same = self.path is not None and source.path is not None and os.path.samefile(self.path, source.path)
        frames = (self.fingerprint or {}).get("frames")
        if same or (frames is not None and frames == (source.fingerprint or {}).get("frames")):
            how = "is the pretraining dataset itself" if same else f"holds the pretraining dataset's frames (a copy: frames fingerprint {frames[:12]})"
            raise ValueError(f"{what} {self.path} {how}: {what} scores the encoder on tasks it was not trained on, so give it "
                             "another dataset (of other tasks), or '' for none.")
        return self

    def verify(self, *, checksums: bool = True) -> list[str]:
        """Compare the dataset's files with the manifests written beside them: one line per
        missing, resized or (with ``checksums``, reading every byte) altered file."""
        if self.path is None:
            return []
        folders = [self.path / DATA_DIR] + ([self.path / VALUES_DIR] if (self.path / VALUES_DIR).exists() else [])
        return [problem for folder in folders for problem in verify_manifest(folder, checksums=checksums)]

    def save(self, path: str | os.PathLike) -> OfflineDataset:
        """Write the dataset to a new folder and return it memory-mapped from there."""
        path = Path(path)
        if (path / METADATA_FILE).exists() or (path / DATA_DIR).exists():
            raise FileExistsError(f"{path} already holds a dataset; choose another path.")
        lock = claim_dataset_dir(path)  # a new or empty folder (the writer's rule): refused, nothing is made
        try:
            path = lock.folder
            frames = self.data.exclude(VALUE)
            write_memmap([frames], path / DATA_DIR)
            if self.has_values:
                values = self.data.get(VALUE)
                write_memmap([TensorDict({VALUE: values}, batch_size=values.shape)], path / VALUES_DIR,
                             files={VALUES_CONFIG: dict(self.value_config or {})})
            self.metadata.save(path)
        finally:
            lock.give_back()
        return OfflineDataset.load(path)

    @staticmethod
    def concat(datasets: Sequence[OfflineDataset], path: str | os.PathLike | None = None) -> OfflineDataset:
        """One multi-task dataset from several; tasks with the same name merge.

        Episode ids are renumbered to stay unique. Monte Carlo values are not carried over
        (a per-task normalisation depends on all frames of a task): call :meth:`add_values`
        on the result.
        """
        if not datasets:
            raise ValueError("concat needs at least one dataset.")
        shapes = {tuple(d.metadata.frame_shape) for d in datasets}
        if len(shapes) > 1:
            raise ValueError(f"datasets have different frame shapes {sorted(shapes)}; resize them first.")
        tasks: list[TaskInfo] = []
        parts = []
        offset = 0
        for i, ds in enumerate(datasets):
            remap = []
            for t in ds.metadata.tasks:
                names = [u.name for u in tasks]
                if t.name in names:
                    known = tasks[names.index(t.name)]
                    if known.env != t.env and None not in (known.env, t.env):
                        raise ValueError(
                            f"task {t.name!r} comes from env {known.env!r} in one dataset and "
                            f"{t.env!r} in dataset {i}; rename one of them."
                        )
                    remap.append(names.index(t.name))
                else:
                    tasks.append(t)
                    remap.append(len(tasks) - 1)
            frames = ds.data.exclude(VALUE).clone(recurse=False)
            frames.set(TASK, torch.tensor(remap, dtype=torch.long)[ds.data.get(TASK)])
            frames.set(EPISODE, ds.data.get(EPISODE) + offset)
            offset += ds.num_episodes
            parts.append(frames)
        keys = [sorted(map(str, p.keys(True, True))) for p in parts]
        if any(k != keys[0] for k in keys):
            raise ValueError(f"datasets have different keys: {keys}.")
        metadata = DatasetMetadata(
            tasks=tasks,
            frame_shape=tuple(datasets[0].metadata.frame_shape),
            num_frames=sum(len(d) for d in datasets),
            num_episodes=offset,
            extra={"concatenated_from": [str(d.path) if d.path else "<memory>" for d in datasets]},
        )
        if path is None:
            return OfflineDataset(torch.cat(parts), metadata)
        path = Path(path)
        if (path / METADATA_FILE).exists() or (path / DATA_DIR).exists():
            raise FileExistsError(f"{path} already holds a dataset; choose another path.")
        lock = claim_dataset_dir(path)  # a new or empty folder (the writer's rule): refused, nothing is made
        try:
            path = lock.folder
            write_memmap(parts, path / DATA_DIR)
            metadata.save(path)
        finally:
            lock.give_back()
        return OfflineDataset.load(path)

    # -- values ---------------------------------------------------------------------
    @property
    def has_values(self) -> bool:
        return VALUE in self.data.keys()

    def add_values(
        self,
        gamma: float = 0.95,
        *,
        reset_on_reward: bool = False,
        binarize: bool = True,
        normalize: bool = False,
        allow_open_end: bool = False,
    ) -> OfflineDataset:
        """Compute ``"mc_value"`` (paper Eq. 3) for every frame; persisted if on disk.

        See :class:`MonteCarloValue` for the options. Replaces earlier values.
        """
        transform = MonteCarloValue(
            gamma,
            reset_on_reward=reset_on_reward,
            binarize=binarize,
            normalize=normalize,
            allow_open_end=allow_open_end,
            task_names=self.task_names,
        )
        values = transform.compute(self.data)
        config = transform.config()
        if self.path is not None:
            digest = self._write_values(self.path, values, config)
            self.fingerprint = {**(self.fingerprint or {}), "values": digest}
        self.data.set(VALUE, values)
        self.value_config = config
        return self

    @staticmethod
    def _write_values(path: Path, values: torch.Tensor, config: Mapping[str, Any]) -> str | None:
        """Replace ``path``'s values under the dataset's lock (a second writer, or a
        collection still writing the folder, is refused); returns their fingerprint.

        The new values are written whole beside the old ones, then swapped in by two
        renames: ``values`` -> ``.old_values``, then the new folder -> ``values``. A
        reader between the two reads ``.old_values``; a writer killed between them leaves
        the old values in ``.old_values``, which the next writer puts back first. So a
        reader sees the old values or the new ones, whole, whatever moment a kill comes;
        and a reader that has mapped the old files keeps them until it closes (the frames
        beside them are never touched)."""
        target, new, old = path / VALUES_DIR, path / f".new_{VALUES_DIR}", path / OLD_VALUES_DIR
        with FolderLock(path, "dataset"), exclusive_over_readers(path / METADATA_FILE, str(path)):
            if not target.exists() and old.exists():  # a writer killed between its two renames
                os.rename(old, target)
            for stale in (new, old):
                if stale.exists():
                    shutil.rmtree(stale)
            write_memmap([TensorDict({VALUE: values}, batch_size=values.shape)], new, files={VALUES_CONFIG: dict(config)})
            if target.exists():
                os.rename(target, old)
            os.rename(new, target)
            if old.exists():
                shutil.rmtree(old)
            digest = _manifest_digest(target)
        (path / LOCK_FILE).unlink(missing_ok=True)  # a finished dataset holds no lock file (nor the one a kill left)
        return digest

    def value_index(self, value_key: str = VALUE):
        """A :class:`ValueIndex` over this dataset's values (computed with :meth:`add_values`)."""
        from .value_index import ValueIndex

        return ValueIndex.from_tensordict(self.data, value_key=value_key, num_tasks=self.num_tasks)

    # -- access ---------------------------------------------------------------------
    def __len__(self) -> int:
        return self.data.numel()

    @property
    def task_names(self) -> list[str]:
        return self.metadata.task_names

    @property
    def num_tasks(self) -> int:
        return len(self.metadata.tasks)

    @property
    def num_episodes(self) -> int:
        return self.metadata.num_episodes

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return tuple(self.data.get(PIXELS).shape[1:])

    def as_storage(self) -> DatasetStorage:
        """The frames as a TorchRL ``TensorStorage`` (no copy): a :class:`DatasetStorage`,
        which reads sampled images from the files instead of the memory map."""
        return DatasetStorage(self.data)

    def as_replay_buffer(
        self,
        sampler=None,
        *,
        batch_size: int | None = None,
        transform=None,
        generator: torch.Generator | None = None,
        prefetch: int | None = None,
        **kwargs,
    ) -> TensorDictReplayBuffer:
        """A read-only ``TensorDictReplayBuffer`` over the dataset.

        ``sampler`` defaults to ``RandomSampler``; the buffer's ``generator`` seeds it.
        """
        return TensorDictReplayBuffer(
            storage=self.as_storage(),
            writer=ImmutableDatasetWriter(),
            sampler=sampler if sampler is not None else RandomSampler(),
            batch_size=batch_size,
            transform=transform,
            generator=generator,
            prefetch=prefetch,
            **kwargs,
        )

    def check(self, *, values: bool = True) -> OfflineDataset:
        """Raise :class:`DatasetError` (one line: the folder, the first problems, how to
        see them all) unless :meth:`validate` finds nothing: the checks of ``vep inspect``,
        which every command that reads a dataset runs before using it (``values=False``:
        not the values, for a command about to replace them). Returns the dataset."""
        problems = [p for p in self.validate() if values or p.key != VALUE]
        if problems:
            shown = "; ".join(map(str, problems[:3])) + ("; ..." if len(problems) > 3 else "")
            where = self.path or "the dataset"
            raise DatasetError(f"{where} fails the dataset checks ({len(problems)} problem(s): {shown}): `vep inspect {where}` "
                               "lists them; fix metadata.json or re-create the dataset.")
        return self

    def validate(self):
        """Every problem found, each a :class:`DatasetProblem` with its key and cause."""
        from .validation import validate_dataset

        return validate_dataset(self.data, self.metadata, self.value_config)

    def summary(self, bins: int = 10) -> dict[str, Any]:
        from .validation import summarize_dataset

        return summarize_dataset(self.data, self.metadata, bins=bins)

    def __repr__(self) -> str:
        where = str(self.path) if self.path else "memory"
        return (
            f"OfflineDataset(frames={len(self)}, episodes={self.num_episodes}, "
            f"tasks={self.task_names}, frame_shape={self.frame_shape}, values="
            f"{self.value_config if self.has_values else None}, at={where})"
        )


OfflineDatasetWriter.dataset_type = OfflineDataset
