"""Run directories and their checkpoints, shared by ``vep pretrain``, ``vep train`` and
``vep experiment``.

A run directory is claimed with :func:`open_run_dir`: it is locked for as long as the run
goes (a second process fails at once, naming the first one's pid), and it must be new or
empty, or, with ``--resume``, hold a run of the same kind: a folder holding anything else
is never written to. A checkpoint is a folder ``RUN/checkpoints/step_XXXXXXXX/``; its ``COMPLETE`` marker is
written last, so a run killed while checkpointing resumes from the previous one. State
files go through a temporary name and a rename, and are read back with
``weights_only=True`` (tensors and plain containers, never code) onto the CPU, whatever
device wrote them: the run moves what it needs to its own device.

A run's scalars go to a TorchRL logger (:func:`make_logger`): CSV files or TensorBoard
events under ``RUN/logs``, or a Weights & Biases or MLflow run (docs/devices.md, Trackers).
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

import torch

from .data.memmap_io import write_atomic
from .errors import CheckpointError
from .files import read_json, read_text_bounded
from .locks import LOCK_FILE, FolderLock, claim, folder_entries, other_files

__all__ = [
    "available_memory",
    "check_logger",
    "check_memory",
    "check_run_dir",
    "checkpoint_contents",
    "checkpoint_dir",
    "close_logger",
    "complete_checkpoints",
    "finish_checkpoint",
    "flat_settings",
    "forget_unstarted",
    "give_back",
    "load_state",
    "make_logger",
    "open_run_dir",
    "run_kind",
    "save_state",
]

COMPLETE = "COMPLETE"
#: the largest CSV log a resumed run reads back (a run logs a few MB)
_MAX_LOG_BYTES = 1 << 30
#: the file that marks each kind of run finished
FINISHED = {"pretrain": "summary.json", "train": "metrics.json", "experiment": "report"}


def run_kind(run_dir: str | os.PathLike) -> str | None:
    """The kind of run (``"pretrain"``, ``"train"``, ``"experiment"``) ``run_dir`` holds, or
    ``None`` when it holds none."""
    run_dir = Path(run_dir)
    if (run_dir / "experiment.json").exists():
        return "experiment"
    try:
        saved = read_json(run_dir / "config.json", what="run config")
    except (OSError, ValueError):
        return None
    if not isinstance(saved, dict):
        return None
    if saved.get("kind") in FINISHED:
        return saved["kind"]
    config = saved.get("config") if isinstance(saved.get("config"), dict) else {}
    # runs from before config.json named its kind
    return "pretrain" if "method" in config else "train" if "ppo" in config else None


def check_run_dir(run_dir: str | os.PathLike, kind: str, *, resume: bool, in_use: bool = True) -> None:
    """Raise unless ``run_dir`` may hold a ``kind`` run: without ``resume`` it must be new
    or empty; with it, it must hold a ``kind`` run (one with no checkpoint yet starts
    over). With ``in_use``, a folder another process holds is refused as in use first,
    whatever it holds. Reads only; :func:`open_run_dir` also takes the lock."""
    run_dir = Path(run_dir)
    if run_dir.exists() and not run_dir.is_dir():
        raise FileExistsError(f"run_dir {run_dir} is a file; choose a folder.")
    if in_use:
        FolderLock(run_dir, "run_dir").check_free()
    entries = folder_entries(run_dir)
    held = run_kind(run_dir)
    if (not entries and not resume) or (held == kind and resume):
        return
    if held == kind:
        if (run_dir / FINISHED[kind]).exists():
            raise FileExistsError(f"{run_dir} holds a finished {kind} run: use --resume (it returns at once) or a new run_dir.")
        raise FileExistsError(f"{run_dir} holds an unfinished {kind} run: pass --resume to continue it, or choose a new run_dir.")
    if not entries:
        raise FileNotFoundError(f"--resume: {run_dir} holds no {kind} run to continue; drop --resume to start one.")
    what = f"a {held} run" if held else other_files(entries)
    raise FileExistsError(f"{run_dir} holds {what}, not a {kind} run: choose a new or empty run_dir; nothing in it was changed.")


def open_run_dir(run_dir: str | os.PathLike, kind: str, *, resume: bool) -> FolderLock:
    """Lock ``run_dir`` (creating it) and check it with :func:`check_run_dir`; returns
    the held lock (release it when the run ends). On an error nothing in the folder is
    changed and the lock is released."""
    # before the folder is created, and again, under the lock, now that no one else can write it
    return claim(run_dir, "run_dir", lambda: check_run_dir(run_dir, kind, resume=resume, in_use=False))


def available_memory() -> int | None:
    """Bytes of memory this machine can give a process now (``MemAvailable``), or ``None``
    where the system does not say."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB"):
        if n < 1024 or unit == "TB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    raise AssertionError  # the loop returns at TB


def check_memory(needed: int, what: str, fix: str) -> None:
    """Raise ``ValueError`` before anything is allocated when ``what`` (the settings and
    the estimate's terms) needs more than the machine's available memory; ``fix`` says
    which setting to lower."""
    free = available_memory()
    if free is not None and needed > free:
        raise ValueError(f"{what} needs at least {_size(needed)} of memory, and this machine has {_size(free)} "
                         f"available: {fix}.")


def forget_unstarted(lock: FolderLock, kind: str) -> None:
    """After a run failed before its first complete checkpoint: remove what it wrote (its
    config, logs, half-written checkpoints), then the lock, then the folder if the run made
    it, so the same command starts afresh instead of asking for ``--resume``. A run with a
    complete checkpoint or finished is left whole, for ``--resume``."""
    run_dir = lock.folder
    if not lock.held or complete_checkpoints(run_dir) or (run_dir / FINISHED[kind]).exists():
        return
    for entry in run_dir.iterdir():
        if entry.name != LOCK_FILE:
            shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
    give_back(lock)


def give_back(lock: FolderLock) -> None:
    """Release a run folder claimed by a command that failed before writing to it: the lock,
    its file, and the folder itself if the command made it and it is empty."""
    lock.give_back()


def checkpoint_dir(run_dir: str | os.PathLike, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step_{int(step):08d}"


def complete_checkpoints(run_dir: str | os.PathLike) -> list[Path]:
    """The run's complete checkpoints, oldest first."""
    root = Path(run_dir) / "checkpoints"
    if not root.exists():
        return []
    return sorted(p for p in root.glob("step_*") if (p / COMPLETE).exists())


def save_state(state: dict[str, Any], path: str | os.PathLike) -> None:
    """Write ``state`` with ``torch.save`` through a temporary file and a rename
    (:func:`~vep_torchrl.data.memmap_io.write_atomic`); its size is known before the file
    is opened, so a full disk is a clear :class:`~vep_torchrl.errors.NoSpaceError` and the
    previous checkpoint stays whole."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_atomic(path, buffer.getbuffer())


def load_state(path: str | os.PathLike) -> dict[str, Any]:
    """Read a state written by :func:`save_state`: tensors and plain containers only
    (``weights_only=True``), never code; whatever its bytes, a file that is not such a
    mapping is a :class:`CheckpointError` naming it."""
    try:
        state = torch.load(path, weights_only=True, map_location="cpu")  # a GPU run's state loads anywhere
    except FileNotFoundError:
        raise
    except Exception as err:  # random bytes raise whatever the zip and unpickling code meet first
        # torch's own message advises weights_only=False, which would run the file's code
        raise CheckpointError(
            f"{path} is corrupt or not a vep-torchrl checkpoint ({type(err).__name__}); it holds more than tensors and "
            "plain containers, or was cut short. Delete this checkpoint folder to resume from the one before it."
        ) from None
    if not isinstance(state, dict):
        raise CheckpointError(f"{path} holds a {type(state).__name__}, not a vep-torchrl checkpoint's mapping. Delete this "
                              "checkpoint folder to resume from the one before it.")
    return state


@contextlib.contextmanager
def checkpoint_contents(path: str | os.PathLike):
    """Around code that applies a state read with :func:`load_state`: an entry missing or
    of the wrong kind (a ``KeyError``, a shape mismatch...) becomes a :class:`CheckpointError`
    naming the file, not "missing key 'model'"."""
    try:
        yield
    except CheckpointError:
        raise
    except (KeyError, TypeError, ValueError, IndexError, AttributeError, RuntimeError) as err:
        what = f"no entry {err.args[0]!r}" if isinstance(err, KeyError) and err.args else f"{type(err).__name__}: {err}"
        raise CheckpointError(f"{path} does not hold what a vep-torchrl checkpoint holds ({what}); it is damaged or from "
                              "another version. Delete this checkpoint folder to resume from the one before it.") from None


def finish_checkpoint(path: Path, step: int, keep: int) -> None:
    """Mark ``path`` complete, then delete all but the newest ``keep`` complete checkpoints."""
    (path / COMPLETE).write_text(str(int(step)))
    for old in complete_checkpoints(path.parent.parent)[:-keep]:
        shutil.rmtree(old, ignore_errors=True)
    # hidden folders of writes a killed process left (the run's lock says none is going on)
    for stale in path.parent.glob(".step_*"):
        shutil.rmtree(stale, ignore_errors=True)


#: the loggers :func:`make_logger` builds, and the pip extra each tracker's package comes with
LOGGERS = ("csv", "tensorboard", "wandb", "mlflow", "none")
_TRACKER_PACKAGES = {"tensorboard": ("tensorboard",), "wandb": ("wandb",), "mlflow": ("mlflow",)}


def check_logger(kind: str) -> None:
    """Raise unless ``kind`` names a logger :func:`make_logger` builds and its package is
    installed (run configs call it in ``validate``, so a bad name fails before anything runs)."""
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {kind!r}.")
    import importlib.util

    missing = [p for p in _TRACKER_PACKAGES.get(kind, ()) if importlib.util.find_spec(p) is None]
    if missing:
        raise ValueError(f"logger={kind} needs the {' and '.join(missing)} package{'s' if len(missing) > 1 else ''}: "
                         f"pip install 'vep-torchrl[{kind}]', or use logger=csv.")


def make_logger(kind: str, run_dir: str | os.PathLike, config: dict[str, Any] | None = None):
    """A TorchRL logger for the run in ``run_dir``, with ``config`` (the run's settings)
    attached as its hyperparameters. A resumed run (``--resume``) goes on in the same
    tracker run, resumed from its newest complete checkpoint:

    - ``"csv"``: ``RUN/logs/scalars/<name>.csv`` (a resume appends to them) and the
      settings in ``RUN/logs/texts/hparams0.txt`` (a resume with other settings adds
      ``hparams1.txt``...);
    - ``"tensorboard"``: event files under ``RUN/logs``; a resume marks its start so that
      TensorBoard drops the points a killed start logged after that checkpoint;
    - ``"wandb"``: a Weights & Biases run named after ``run_dir``, its files under
      ``RUN/logs/wandb``; ``WANDB_MODE=offline`` keeps it on this machine (``wandb sync``
      uploads it later); ``WANDB_PROJECT`` names the project (default ``vep-torchrl``). Its
      id is kept in ``RUN/logs/wandb_run_id``;
    - ``"mlflow"``: an MLflow run in the experiment named after ``run_dir``, in the local
      file store ``RUN/logs/mlruns``. Its id is kept in ``RUN/logs/mlflow_run_id``; a
      resume that changes a setting tags the run ``resumed.<key>`` (MLflow's parameters
      never change);
    - ``"none"``: ``None``.

    Close it with :func:`close_logger`."""
    check_logger(kind)
    if kind == "none":
        return None
    from torchrl.record import loggers

    run_dir = Path(run_dir)
    logs = run_dir / "logs"
    settings = flat_settings(config) if config is not None else None
    if kind == "csv":
        _drop_cut_rows(logs / "scalars")
        logger = loggers.CSVLogger(exp_name="logs", log_dir=str(run_dir))
        if settings is not None:
            _write_csv_settings(logger, logs / "texts", settings)
        return logger
    if kind == "tensorboard":
        resumed = any(logs.glob("events.out.tfevents.*"))
        logger = loggers.TensorboardLogger(exp_name="logs", log_dir=str(run_dir))
        if resumed:  # what torch's SummaryWriter(purge_step=...) writes
            from tensorboard.compat.proto.event_pb2 import Event, SessionLog

            step = _resumed_step(run_dir)
            logger.experiment.file_writer.add_event(Event(step=0 if step is None else step + 1,
                                                          session_log=SessionLog(status=SessionLog.START)))
    elif kind == "wandb":
        logs.mkdir(parents=True, exist_ok=True)
        id_file = logs / "wandb_run_id"
        if not id_file.exists():
            import uuid

            id_file.write_text(uuid.uuid4().hex[:16])
        logger = loggers.WandbLogger(exp_name=str(run_dir), save_dir=str(logs), id=read_text_bounded(id_file, what="W&B run id", max_bytes=4096).strip(),
                                     project=os.environ.get("WANDB_PROJECT", "vep-torchrl"),
                                     offline=os.environ.get("WANDB_MODE") in ("offline", "dryrun"))
    else:
        logger = _mlflow_logger(run_dir, logs)
        if settings is not None:
            _log_mlflow_settings(logger, settings)
        return logger
    if settings is not None:
        logger.log_hparams(settings)
    return logger


def _resumed_step(run_dir: Path) -> int | None:
    """The step (frames for ``vep train``) of the checkpoint a run resumes from, its newest
    complete one; ``None`` when it has none (it starts over, at step 0)."""
    found = complete_checkpoints(run_dir)
    return int(found[-1].name.removeprefix("step_")) if found else None


def _drop_cut_rows(scalars: Path) -> None:
    """Drop a CSV's last row where a kill cut it short: the resumed run appends after it."""
    for file in scalars.rglob("*.csv") if scalars.is_dir() else ():
        text = read_text_bounded(file, what="CSV log", max_bytes=_MAX_LOG_BYTES)
        if text and not text.endswith("\n"):
            write_atomic(file, text[: text.rfind("\n") + 1].encode())


def _write_csv_settings(logger, texts: Path, settings: dict[str, Any]) -> None:
    """The settings as ``hparams<N>.txt`` (the text of TorchRL's ``CSVLogger.log_hparams``):
    ``hparams0.txt`` for the first start, a new one for a resume whose settings differ
    from the newest, none for a resume with the same settings."""
    found = {int(m.group(1)): p for p in texts.glob("hparams*.txt") if (m := re.fullmatch(r"hparams(\d+)\.txt", p.name))}
    text = "\n".join(f"{key}: {value}" for key, value in sorted(settings.items()))
    if not found or read_text_bounded(found[max(found)], what="settings log") != text:
        logger.experiment.add_text("hparams", text, global_step=max(found, default=-1) + 1)


def _mlflow_logger(run_dir: Path, logs: Path):
    """TorchRL's ``MLFlowLogger``, which opens a new MLflow run at each start, made to go
    on in the run whose id ``RUN/logs/mlflow_run_id`` keeps."""
    import warnings

    import mlflow
    from mlflow.exceptions import MlflowException
    from torchrl.record.loggers import MLFlowLogger

    logs.mkdir(parents=True, exist_ok=True)
    id_file = logs / "mlflow_run_id"
    # a file store keeps the run's tracking beside it, with no server or database; MLflow 3
    # keeps file stores in maintenance mode behind this opt-in (docs/devices.md, Trackers)
    os.environ.setdefault("MLFLOW_ALLOW_FILE_STORE", "true")
    uri = (logs / "mlruns").resolve().as_uri()

    class ResumedMLFlowLogger(MLFlowLogger):
        def _create_experiment(self):
            saved = read_text_bounded(id_file, what="MLflow run id", max_bytes=4096).strip() if id_file.exists() else ""
            if saved:
                try:
                    run = mlflow.start_run(run_id=saved)
                except MlflowException as err:
                    warnings.warn(f"{id_file} names MLflow run {saved}, which {uri} does not hold ({err.error_code}): "
                                  "this start logs to a new run.", stacklevel=2)
                else:
                    self.id = run.info.experiment_id
                    return run
            run = super()._create_experiment()
            id_file.write_text(run.info.run_id)
            return run

    return ResumedMLFlowLogger(exp_name=str(run_dir), tracking_uri=uri)


def _log_mlflow_settings(logger, settings: dict[str, Any]) -> None:
    """The settings as the MLflow run's parameters: those a resumed run already has are
    kept (MLflow refuses to change one), and a value a resume changed is the tag
    ``resumed.<key>``."""
    import mlflow

    logged = mlflow.get_run(logger.experiment.info.run_id).data.params
    new = {key: value for key, value in settings.items() if key not in logged}
    if new:
        mlflow.log_params(new)
    changed = {f"resumed.{key}": value for key, value in settings.items() if key in logged and logged[key] != str(value)}
    if changed:
        mlflow.set_tags(changed)


def close_logger(logger) -> None:
    """Flush and close a logger of :func:`make_logger` (``None``: nothing to close), so that
    the next run of the same process (an experiment's steps) starts a tracker run of its own."""
    if logger is None:
        return
    logger.close()
    from torchrl.record.loggers import MLFlowLogger

    if isinstance(logger, MLFlowLogger):  # mlflow's ActiveRun has no close() for torchrl to call
        import mlflow

        mlflow.end_run()


def flat_settings(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``config`` with its sections flattened into dotted keys (``optimizer.lr``) and values
    that every tracker stores (numbers, strings, booleans; others as their JSON text), so
    that runs compare setting by setting in W&B, MLflow and TensorBoard."""
    flat: dict[str, Any] = {}
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            flat.update(flat_settings(value, f"{name}."))
        elif isinstance(value, (bool, int, float, str)):
            flat[name] = value
        else:
            flat[name] = json.dumps(value, default=str)
    return flat
