"""Keys and metadata of the offline dataset contract (docs/design.md, The dataset contract)."""

from __future__ import annotations

import dataclasses
import numbers
import os
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from ..files import read_json, strict_json

PIXELS = "pixels"
REWARD = ("next", "reward")
DONE = ("next", "done")
TERMINATED = ("next", "terminated")
TRUNCATED = ("next", "truncated")
EPISODE = "episode"
TASK = "task"
STEP = "step"
VALUE = "mc_value"
#: optional: the simulator's low-dimensional state when each frame was shown, float or uint8
#: ``[N, D]`` (ALE RAM, a navigation pose, the ant's joints and goal); read by the state-ceiling
#: diagnostic, never by pretraining, which learns from the pixels alone
STATE = "state"

FORMAT_VERSION = 1
METADATA_FILE = "metadata.json"


def first_boundary_mismatch(episode: torch.Tensor, done: torch.Tensor) -> tuple[int, str] | None:
    """The first ``i`` where "the episode id changes after frame i" disagrees with ``done[i]``,
    with the cause; ``None`` when episodes are contiguous runs ended by ``done``."""
    change = episode[1:] != episode[:-1]
    bad = change != done[:-1]
    if not bool(bad.any()):
        return None
    i = int(bad.nonzero()[0])
    if bool(change[i]):
        return i, "the episode id changes without a done flag"
    return i, "a done flag is followed by a frame of the same episode"


def first_step_mismatch(step: torch.Tensor, done: torch.Tensor) -> int | None:
    """The first ``i`` where ``step[i + 1]`` is not ``step[i] + 1`` (or 0 after a done)."""
    expected = torch.where(done[:-1], 0, step[:-1] + 1)
    bad = step[1:] != expected
    return int(bad.nonzero()[0]) if bool(bad.any()) else None


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape a dataset or a run, for provenance."""
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for name in ("vep-torchrl", "torch", "torchrl", "tensordict", "numpy", "gymnasium", "ale-py"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            continue
    return out


def write_json_atomic(path: str | os.PathLike, obj: Any) -> None:
    """Write standard JSON (:func:`strict_json`: a NaN is ``null``) so that a crash leaves
    either the old file or the new one, never half
    (:func:`~vep_torchrl.data.memmap_io.write_atomic`: the umask's mode, a full disk is one line)."""
    from .memmap_io import write_atomic

    write_atomic(path, strict_json(obj, indent=2, sort_keys=True).encode())


#: the longest task name a dataset may be written with
MAX_TASK_NAME = 200


def shown(text: str) -> str:
    """``text`` safe to print: every character that is not printable (control characters,
    ANSI escapes, carriage returns, bidi overrides) written as its escape (``\\x1b``,
    ``\\u202e``), so that a name read from a file cannot rewrite the terminal's output."""
    return "".join(c if c.isprintable() else ascii(c)[1:-1] for c in str(text))


def check_task_names(names: list[str], source: str = "tasks") -> None:
    """Raise ``ValueError`` unless every task name is printable (no control or formatting
    characters), not blank, at most :data:`MAX_TASK_NAME` characters, and unique: what a
    dataset is written with (names read back are printed through :func:`shown`, or with
    ``!r``, which escapes the same characters)."""
    for i, name in enumerate(names):
        bad = [c for c in name if not c.isprintable()]
        if bad or not name.strip() or len(name) > MAX_TASK_NAME:
            why = (f"holds {len(bad)} control or formatting character(s) ({shown(''.join(dict.fromkeys(bad)))})" if bad
                   else "is blank" if not name.strip() else f"is {len(name)} characters, more than {MAX_TASK_NAME}")
            raise ValueError(f"{source}[{i}]: task name {name[:60]!r} {why}; task names are printed, so they "
                             "take letters, digits, spaces and punctuation: rename it.")
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise ValueError(f"{source}: task names must be unique, and {repeated} appear more than once: "
                         "rename them, or merge their frames into one task.")


@dataclass
class TaskInfo:
    """Where one task's frames come from: one entry of a dataset's ``metadata.json``.

    Args:
        name: the task's name (printable, unique in its dataset), e.g. a game or a city.
        env: the environment that produced the frames, as text (``None``: unknown).
        behaviour_policy: who played the episodes, as text (``None``: unknown).
        seed: the collection's seed (``None``: unknown).
        notes: further information (JSON-serialisable).

    :meth:`coerce` accepts a name, a mapping of these fields or a ``TaskInfo``: what the
    ``tasks`` arguments of :class:`OfflineDatasetWriter` and :class:`OfflineDataset` take.

    Examples:
        >>> from vep_torchrl import TaskInfo
        >>> TaskInfo.coerce("Breakout")
        TaskInfo(name='Breakout', env=None, behaviour_policy=None, seed=None, notes={})
        >>> TaskInfo.coerce({"name": "Pong", "seed": 3, "notes": {"split": "mixed"}})
        TaskInfo(name='Pong', env=None, behaviour_policy=None, seed=3, notes={'split': 'mixed'})
    """

    name: str
    env: str | None = None
    behaviour_policy: str | None = None
    seed: int | None = None
    notes: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def coerce(cls, task: TaskInfo | str | dict) -> TaskInfo:
        if isinstance(task, TaskInfo):
            return task
        if isinstance(task, str):
            if not task:
                raise ValueError("a task name must be a non-empty string, got ''.")
            return cls(name=task)
        if isinstance(task, dict):
            known = [f.name for f in dataclasses.fields(cls)]
            unknown = sorted(set(task) - set(known), key=str)
            if unknown:
                raise ValueError(
                    f"task {task.get('name', task)!r} has unknown key(s) {unknown}; a task mapping takes {known} "
                    "(put other information under 'notes')."
                )
            name = task.get("name")
            if not isinstance(name, str) or not name:
                raise ValueError(f"a task mapping needs a 'name' (a non-empty string), got {task!r}.")
            for key in ("env", "behaviour_policy"):
                if task.get(key) is not None and not isinstance(task[key], str):
                    raise ValueError(f"task {name!r}: {key} must be a string or null, got {task[key]!r}.")
            seed = task.get("seed")
            if seed is not None and (not isinstance(seed, numbers.Integral) or isinstance(seed, bool)):
                raise ValueError(f"task {name!r}: seed must be an integer or null, got {seed!r}.")
            if not isinstance(task.get("notes", {}), dict):
                raise ValueError(f"task {name!r}: notes must be a mapping, got {task['notes']!r}.")
            return cls(**task)
        raise TypeError(f"a task is a name, a dict or a TaskInfo, got {type(task).__name__}.")


@dataclass
class DatasetMetadata:
    """The ``metadata.json`` beside a dataset's tensors (docs/design.md, The dataset contract).

    Args:
        tasks: the tasks, indexed by the frames' task ids.
        frame_shape: the shape of one frame, ``(C, H, W)``.
        num_frames: the number of frames.
        num_episodes: the number of episodes.
        versions: versions of the packages that wrote the dataset (default: the installed ones).
        created: creation time, ISO 8601 in UTC (default: now).
        format_version: the dataset format's version.
        extra: further information (the collector's or importer's settings).

    Examples:
        >>> import tempfile
        >>> from vep_torchrl import DatasetMetadata, TaskInfo
        >>> metadata = DatasetMetadata(tasks=[TaskInfo("a"), TaskInfo("b")], frame_shape=(1, 8, 8),
        ...                            num_frames=10, num_episodes=2)
        >>> metadata.task_names, metadata.to_dict()["frame_shape"]
        (['a', 'b'], [1, 8, 8])
        >>> folder = tempfile.mkdtemp()
        >>> metadata.save(folder)  # writes folder/metadata.json
        >>> DatasetMetadata.load(folder) == metadata
        True
    """

    tasks: list[TaskInfo]
    frame_shape: tuple[int, ...]
    num_frames: int
    num_episodes: int
    versions: dict[str, str] = field(default_factory=package_versions)
    created: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat())
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def task_names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["frame_shape"] = list(self.frame_shape)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "metadata") -> DatasetMetadata:
        """Read a ``metadata.json`` mapping; ``source`` (the file) starts every error message."""
        corrupt = "the dataset metadata is corrupted (rewrite it, or re-create the dataset)"
        if not isinstance(d, dict):
            raise ValueError(f"{source} must hold a JSON object of metadata fields, got {type(d).__name__}; {corrupt}.")
        required = {"tasks", "frame_shape", "num_frames", "num_episodes"}
        missing = sorted(required - set(d))
        if missing:
            raise ValueError(f"{source} lacks the field(s) {missing}; it is not a vep-torchrl dataset.")

        def bad(field_name: str, expected: str) -> ValueError:
            value = d[field_name]
            return ValueError(f"{source}: field {field_name!r} must be {expected}, got {value!r} ({type(value).__name__}); {corrupt}.")

        def is_int(value: Any) -> bool:
            return isinstance(value, int) and not isinstance(value, bool)

        if "format_version" in d and not is_int(d["format_version"]):
            raise bad("format_version", "an integer")
        if d.get("format_version", FORMAT_VERSION) > FORMAT_VERSION:
            raise ValueError(
                f"{source} has format version {d['format_version']}, newer than this vep-torchrl "
                f"reads ({FORMAT_VERSION}); upgrade vep-torchrl."
            )
        tasks = d["tasks"]
        if not isinstance(tasks, (list, tuple)):
            raise bad("tasks", "a list of task names or mappings")
        coerced = []
        for i, task in enumerate(tasks):
            if not isinstance(task, (str, dict, TaskInfo)):
                raise ValueError(
                    f"{source}: field 'tasks' must be a list of task names or mappings, and tasks[{i}] is "
                    f"{task!r} ({type(task).__name__}); {corrupt}."
                )
            try:
                coerced.append(TaskInfo.coerce(task))
            except (TypeError, ValueError) as err:
                raise ValueError(f"{source}: tasks[{i}]: {err}") from None
        names = [t.name for t in coerced]
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:  # which task a name means would depend on the reader
            raise ValueError(f"{source}: field 'tasks' names {repeated} more than once; {corrupt}.")
        shape = d["frame_shape"]
        if not isinstance(shape, (list, tuple)) or not all(is_int(n) and n >= 1 for n in shape):
            raise bad("frame_shape", "a list of positive integers such as [3, 84, 84]")
        for name in ("num_frames", "num_episodes"):
            if not is_int(d[name]) or d[name] < 0:
                raise bad(name, "an integer >= 0")
        for name, kind, expected in (("versions", dict, "a mapping"), ("extra", dict, "a mapping"), ("created", str, "a string")):
            if name in d and not isinstance(d[name], kind):
                raise bad(name, expected)
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in known}
        kwargs["tasks"] = coerced
        kwargs["frame_shape"] = tuple(shape)
        return cls(**kwargs)

    def save(self, directory: str | os.PathLike) -> None:
        check_task_names(self.task_names)
        write_json_atomic(Path(directory) / METADATA_FILE, self.to_dict())

    @classmethod
    def load(cls, directory: str | os.PathLike) -> DatasetMetadata:

        path = Path(directory) / METADATA_FILE
        try:
            d = read_json(path, what="dataset metadata", fix="the dataset metadata is corrupted")
        except FileNotFoundError:
            raise FileNotFoundError(
                f"{path} does not exist: {directory} is not a finished vep-torchrl dataset."
            ) from None
        return cls.from_dict(d, source=str(path))
