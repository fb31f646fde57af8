"""Keys and metadata of the offline dataset contract (DESIGN.md section 2)."""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

PIXELS = "pixels"
REWARD = ("next", "reward")
DONE = ("next", "done")
TERMINATED = ("next", "terminated")
TRUNCATED = ("next", "truncated")
EPISODE = "episode"
TASK = "task"
STEP = "step"
VALUE = "mc_value"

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
    """Write JSON so that a crash leaves either the old file or the new one, never half."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(obj, f, indent=2, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@dataclass
class TaskInfo:
    """Where one task's frames come from."""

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
            return cls(name=task)
        if isinstance(task, dict):
            return cls(**task)
        raise TypeError(f"a task is a name, a dict or a TaskInfo, got {type(task).__name__}.")


@dataclass
class DatasetMetadata:
    """The ``metadata.json`` beside a dataset's tensors."""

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
        required = {"tasks", "frame_shape", "num_frames", "num_episodes"}
        missing = sorted(required - set(d))
        if missing:
            raise ValueError(f"{source} lacks the field(s) {missing}; it is not a vep-torchrl dataset.")
        if d.get("format_version", FORMAT_VERSION) > FORMAT_VERSION:
            raise ValueError(
                f"{source} has format version {d['format_version']}, newer than this vep-torchrl "
                f"reads ({FORMAT_VERSION}); upgrade vep-torchrl."
            )
        known = {f.name for f in dataclasses.fields(cls)}
        kwargs = {k: v for k, v in d.items() if k in known}
        kwargs["tasks"] = [TaskInfo.coerce(t) for t in d["tasks"]]
        kwargs["frame_shape"] = tuple(d["frame_shape"])
        return cls(**kwargs)

    def save(self, directory: str | os.PathLike) -> None:
        write_json_atomic(Path(directory) / METADATA_FILE, self.to_dict())

    @classmethod
    def load(cls, directory: str | os.PathLike) -> DatasetMetadata:
        path = Path(directory) / METADATA_FILE
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(
                f"{path} does not exist: {directory} is not a finished vep-torchrl dataset."
            ) from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path} is not valid JSON ({e}); the dataset metadata is corrupted.") from None
        return cls.from_dict(d, source=str(path))
