"""Checkpoint folders of a run directory, shared by ``vep pretrain`` and ``vep train``.

A checkpoint is a folder ``RUN/checkpoints/step_XXXXXXXX/``; its ``COMPLETE`` marker is
written last, so a run killed while checkpointing resumes from the previous one. State
files go through a temporary name and a rename, and are read back with
``weights_only=True`` (tensors and plain containers, never code).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import torch

__all__ = ["check_logger", "checkpoint_dir", "complete_checkpoints", "finish_checkpoint", "load_state", "make_logger", "save_state"]

COMPLETE = "COMPLETE"


def checkpoint_dir(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{int(step):08d}"


def complete_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The run's complete checkpoints, oldest first."""
    root = Path(run_dir) / "checkpoints"
    if not root.exists():
        return []
    return sorted(p for p in root.glob("step_*") if (p / COMPLETE).exists())


def save_state(state: dict[str, Any], path: str | os.PathLike) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(state, tmp)
    tmp.rename(path)


def load_state(path: str | os.PathLike) -> dict[str, Any]:
    return torch.load(path, weights_only=True)


def finish_checkpoint(path: Path, step: int, keep: int) -> None:
    """Mark ``path`` complete, then delete all but the newest ``keep`` complete checkpoints."""
    (path / COMPLETE).write_text(str(int(step)))
    for old in complete_checkpoints(path.parent.parent)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)


def check_logger(kind: str) -> None:
    """Raise unless ``kind`` names a logger :func:`make_logger` builds (run configs call it
    in ``validate``, so a bad name fails before anything runs)."""
    if kind not in ("csv", "tensorboard", "none"):
        raise ValueError(f"logger must be 'csv', 'tensorboard' or 'none', got {kind!r}.")


def make_logger(kind: str, run_dir: str | os.PathLike):
    """A TorchRL logger writing under ``RUN/logs``: ``"csv"``, ``"tensorboard"`` or ``"none"``."""
    check_logger(kind)
    if kind == "none":
        return None
    from torchrl.record.loggers import CSVLogger

    if kind == "tensorboard":
        import importlib.util

        if importlib.util.find_spec("tensorboard") is None:
            raise ValueError("logger=tensorboard needs the tensorboard package: pip install tensorboard, or use logger=csv.")
        from torchrl.record.loggers import TensorboardLogger

        return TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
    return CSVLogger(exp_name="logs", log_dir=str(run_dir))
