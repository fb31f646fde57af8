"""Import the DQN Replay Dataset and its d4rl-atari repackaging from local folders.

Two layouts hold the same gzip-compressed ``.npy`` arrays of one replay checkpoint
(1M transitions of one game, one run, one epoch):

- d4rl-atari (takuseno/d4rl-atari): ``ROOT/[Game]/[run]/[epoch]/`` with ``observation.gz``,
  ``action.gz``, ``reward.gz``, ``terminal.gz``; splits mixed = epoch 1, medium = 10,
  expert = 50.
- DQN Replay (Dopamine logs): ``.../replay_logs/$store$_observation_ckpt.N.gz`` and the
  same for ``reward`` and ``terminal``.

Row ``i`` is (observation seen, action taken there, reward received after it, terminal):
it maps to ``pixels[i]``, ``("next", "reward")[i]`` and ``("next", "terminated")[i]``.
Actions are not read (VEP uses unlabeled data). A checkpoint cuts episodes at its file
boundary: its last episode is marked truncated, and the partial episode at its start
becomes an episode of its own. Dopamine writes 3 all-black padding frames after every
episode end (for frame stacking); they are dropped by default.

Observations are streamed from the gzip file into the dataset's chunks, so memory stays
bounded even though one checkpoint's frames take 7 GB.
"""

from __future__ import annotations

import gzip
import os
import re
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from ...files import check_regular_file
from ..dataset import OfflineDataset
from ..schema import TaskInfo
from ..writer import OfflineDatasetWriter

__all__ = ["import_d4rl_atari", "import_dqn_replay", "iter_gzip_npy_rows", "read_gzip_npy"]

PADDING_FRAMES = 3  # Dopamine's stack_size - 1


def _open_npy(f):
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy format version {version}.")
    if fortran and len(shape) > 1:
        raise ValueError("Fortran-ordered arrays are not supported.")
    if dtype.hasobject:
        raise ValueError("the file holds Python objects, not a numeric array.")
    return shape, dtype


def _corrupted(path, e: Exception) -> ValueError:
    return ValueError(f"{path} is truncated or corrupted ({type(e).__name__}: {e}); download it again.")


def read_gzip_npy(path: str | os.PathLike) -> np.ndarray:
    """Read a whole gzip-compressed ``.npy`` array (never unpickles)."""
    try:
        with gzip.open(path, "rb") as f:
            return np.load(f, allow_pickle=False)
    except (EOFError, OSError, ValueError) as e:
        raise _corrupted(path, e) from None


def iter_gzip_npy_rows(path: str | os.PathLike, rows: int) -> Iterator[np.ndarray]:
    """Yield a gzip-compressed ``.npy`` array ``rows`` rows at a time, without loading it whole."""
    with gzip.open(path, "rb") as f:
        shape, dtype = _open_npy(f)
        row_bytes = int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize
        left = shape[0]
        while left:
            k = min(rows, left)
            try:
                buf = f.read(k * row_bytes)
            except (EOFError, OSError) as e:
                raise _corrupted(path, e) from None
            if len(buf) != k * row_bytes:
                raise ValueError(f"{path} ends early: it is truncated or corrupted.")
            yield np.frombuffer(buf, dtype=dtype).reshape(k, *shape[1:])
            left -= k


def _checkpoint_files(folder: Path) -> list[dict[str, Path]]:
    """The checkpoints in ``folder``: d4rl-atari names or Dopamine ``$store$`` names, each a
    regular file (``gzip.open`` would block on a named pipe)."""
    out = _d4rl_or_dopamine(folder)
    for files in out:
        for path in files.values():
            check_regular_file(path, what="replay arrays", fix="import a folder of the downloaded .gz files")
    return out


def _d4rl_or_dopamine(folder: Path) -> list[dict[str, Path]]:
    d4rl = {name: folder / f"{name}.gz" for name in ("observation", "reward", "terminal")}
    if all(p.exists() for p in d4rl.values()):
        return [d4rl]
    found: dict[int, dict[str, Path]] = {}
    pattern = re.compile(r"^\$store\$_(observation|reward|terminal)_ckpt\.(\d+)\.gz$")
    for p in folder.iterdir() if folder.is_dir() else ():
        m = pattern.match(p.name)
        if m:
            found.setdefault(int(m.group(2)), {})[m.group(1)] = p
    out = []
    for ckpt in sorted(found):
        files = found[ckpt]
        missing = {"observation", "reward", "terminal"} - set(files)
        if missing:
            raise FileNotFoundError(f"checkpoint {ckpt} in {folder} lacks {sorted(missing)}.")
        out.append(files)
    return out


def _episode_blocks(ends: np.ndarray, n: int, target: int) -> list[tuple[int, int]]:
    """Cut ``[0, n)`` into blocks of whole episodes of about ``target`` frames."""
    blocks, start = [], 0
    for e in ends:
        if e + 1 - start >= target:
            blocks.append((start, e + 1))
            start = e + 1
    if start < n:
        blocks.append((start, n))
    return blocks


def _padding_candidates(terminal: np.ndarray) -> np.ndarray:
    """Rows that are Dopamine's all-black padding right after an episode end."""
    n = terminal.shape[0]
    candidates = np.zeros(n, dtype=bool)
    for k in range(1, PADDING_FRAMES + 1):
        candidates[k:] |= terminal[:-k].astype(bool)
    return candidates


def _import_checkpoint(writer: OfflineDatasetWriter, files: dict[str, Path], task: int,
                       drop_padding: bool, block_frames: int, progress) -> int:
    """Append one checkpoint's frames to ``writer``; returns the number of rows read."""
    reward = read_gzip_npy(files["reward"]).astype(np.float32).reshape(-1)
    terminal = read_gzip_npy(files["terminal"]).astype(bool).reshape(-1)
    n = reward.shape[0]
    if n == 0:
        raise ValueError(f"{files['reward']} holds no rows.")
    if terminal.shape[0] != n:
        raise ValueError(f"{files['terminal']} has {terminal.shape[0]} rows but {files['reward']} has {n}.")
    try:
        with gzip.open(files["observation"], "rb") as f:
            obs_shape, _ = _open_npy(f)
    except (EOFError, OSError) as e:
        raise _corrupted(files["observation"], e) from None
    if obs_shape[0] != n:
        raise ValueError(f"{files['observation']} has {obs_shape[0]} rows but {files['reward']} has {n}.")
    candidates = _padding_candidates(terminal) if drop_padding else np.zeros(n, dtype=bool)
    truncated = np.zeros(n, dtype=bool)
    truncated[-1] = not terminal[-1]  # the file boundary cuts the last episode
    blocks = _episode_blocks(np.flatnonzero(terminal | truncated).tolist(), n, block_frames)
    rows = iter_gzip_npy_rows(files["observation"], block_frames)
    buffer = np.zeros((0,), dtype=np.uint8)
    for start, stop in blocks:
        parts = [buffer] if buffer.size else []
        have = buffer.shape[0] if buffer.size else 0
        while have < stop - start:
            chunk = next(rows)
            parts.append(chunk)
            have += chunk.shape[0]
        obs = np.concatenate(parts) if len(parts) > 1 else parts[0]
        buffer = obs[stop - start:]
        obs = obs[: stop - start]
        if obs.ndim == 3:
            obs = obs[:, None]
        keep = np.ones(stop - start, dtype=bool)
        pad = candidates[start:stop]
        if pad.any():
            black = obs.reshape(obs.shape[0], -1).max(axis=1) == 0
            keep = ~(pad & black & (reward[start:stop] == 0))
        writer.add_frames(
            obs[keep],
            reward[start:stop][keep],
            terminated=terminal[start:stop][keep],
            truncated=truncated[start:stop][keep],
            task=task,
            # dropping padding at a file's end can leave the cut episode without its flag
            allow_open_end=True,
        )
        progress.update(stop - start)
    return n


def import_dqn_replay(
    folders: Sequence[str | os.PathLike],
    path: str | os.PathLike,
    *,
    task: str | TaskInfo,
    drop_padding: bool = True,
    block_frames: int = 50_000,
    checkpoints: Sequence[int] | None = None,
) -> OfflineDataset:
    """Import replay checkpoints from local folders into a one-task dataset at ``path``.

    Args:
        folders: folders holding d4rl-atari files or Dopamine ``$store$`` files.
        path: the new dataset folder.
        task: the task's name (e.g. ``"SpaceInvaders"``) or a :class:`TaskInfo`.
        drop_padding: drop Dopamine's all-black padding frames after episode ends.
        block_frames: frames read at a time (memory bound).
        checkpoints: for ``$store$`` folders, which checkpoint numbers (default: all).

    Returns:
        the new :class:`OfflineDataset`, memory-mapped from ``path``; its
        ``metadata.extra`` counts the rows read (``frames_read``) and the padding frames
        dropped (``padding_frames_dropped``).

    Examples:
        >>> import gzip
        >>> import os
        >>> import tempfile
        >>> import numpy as np
        >>> from vep_torchrl import import_dqn_replay
        >>> logs = os.path.join(tempfile.mkdtemp(), "replay_logs")
        >>> os.makedirs(logs)
        >>> obs = np.random.default_rng(0).integers(1, 256, (9, 8, 8), dtype=np.uint8)
        >>> obs[3:6] = 0  # Dopamine's 3 black padding frames after the episode end at row 2
        >>> arrays = {"observation": obs,
        ...           "reward": np.array([0, 0, 1, 0, 0, 0, 0, 2, 0], dtype=np.float32),
        ...           "terminal": np.array([0, 0, 1, 0, 0, 0, 0, 0, 0], dtype=np.uint8)}
        >>> for name, array in arrays.items():
        ...     with gzip.open(os.path.join(logs, f"$store$_{name}_ckpt.0.gz"), "wb") as f:
        ...         np.save(f, array)
        >>> ds = import_dqn_replay([logs], os.path.join(os.path.dirname(logs), "ds"), task="Breakout")
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape
        (6, 2, ['Breakout'], (1, 8, 8))
        >>> ds.data["next", "reward"].reshape(-1).tolist()  # unclipped rewards, padding dropped
        [0.0, 0.0, 1.0, 0.0, 2.0, 0.0]
        >>> ds.metadata.extra["frames_read"], ds.metadata.extra["padding_frames_dropped"]
        (9, 3)
    """
    info = TaskInfo.coerce(task)
    all_files = []
    for folder in map(Path, folders):
        files = _checkpoint_files(folder)
        if not files:
            raise FileNotFoundError(
                f"{folder} holds no replay checkpoint: expected observation.gz, reward.gz and "
                "terminal.gz (d4rl-atari) or $store$_observation_ckpt.N.gz files (DQN Replay)."
            )
        if checkpoints is not None:
            if _ckpt_number(files[0]) is None:
                raise ValueError(
                    f"{folder} is a d4rl-atari folder (one checkpoint); checkpoints= selects "
                    "$store$ files. Select d4rl-atari folders with import_d4rl_atari(epochs=...)."
                )
            files = [f for f in files if _ckpt_number(f) in set(checkpoints)]
        all_files.extend(files)
    if not all_files:
        raise FileNotFoundError(f"none of the checkpoints {list(checkpoints or [])} exist in {list(folders)}.")
    if info.env is None:
        info.env = "DQN Replay Dataset"
    info.notes.setdefault("files", [str(f["observation"]) for f in all_files])
    writer = OfflineDatasetWriter(path, [info], chunk_frames=block_frames, extra_metadata={"importer": "dqn_replay"})
    with writer:  # on an error the lock is released and the committed chunks stay
        read = 0
        with tqdm(desc=f"import {info.name}", unit="frame") as progress:
            for files in all_files:
                read += _import_checkpoint(writer, files, 0, drop_padding, block_frames, progress)
        writer.extra_metadata.update(frames_read=read, padding_frames_dropped=read - writer.num_frames)
        return writer.close()


def _ckpt_number(files: dict[str, Path]) -> int | None:
    m = re.search(r"_ckpt\.(\d+)\.gz$", files["observation"].name)
    return int(m.group(1)) if m else None


def import_d4rl_atari(
    root: str | os.PathLike,
    game: str,
    path: str | os.PathLike,
    *,
    runs: Sequence[int] | None = None,
    epochs: Sequence[int] | None = None,
    **kwargs,
) -> OfflineDataset:
    """Import ``ROOT/[game]/[run]/[epoch]/`` folders of d4rl-atari into a dataset.

    ``runs`` and ``epochs`` select folders (default: all present, in numeric order); e.g.
    ``epochs=[1]`` is d4rl-atari's "mixed" split, ``[10]`` "medium", ``[50]`` "expert".

    Args:
        root: the d4rl-atari folder, holding one folder per game.
        game: the game's folder name (e.g. ``"Pong"``), also the task's name.
        path: the new dataset folder.
        runs: the run numbers to import (default: all).
        epochs: the epoch numbers to import (default: all).
        **kwargs: passed on to :func:`import_dqn_replay` (``drop_padding``, ``block_frames``).

    Returns:
        the new one-task :class:`OfflineDataset`, memory-mapped from ``path``.

    Examples:
        >>> import gzip
        >>> import os
        >>> import tempfile
        >>> import numpy as np
        >>> from vep_torchrl import import_d4rl_atari
        >>> root = tempfile.mkdtemp()
        >>> folder = os.path.join(root, "Pong", "1", "1")  # ROOT/[game]/[run]/[epoch]
        >>> os.makedirs(folder)
        >>> arrays = {"observation": np.random.default_rng(0).integers(1, 256, (6, 8, 8), dtype=np.uint8),
        ...           "reward": np.array([0, 1, 0, 0, 0, 1], dtype=np.float32),
        ...           "terminal": np.array([0, 1, 0, 0, 0, 0], dtype=np.uint8)}
        >>> for name, array in arrays.items():
        ...     with gzip.open(os.path.join(folder, f"{name}.gz"), "wb") as f:
        ...         np.save(f, array)
        >>> ds = import_d4rl_atari(root, "Pong", os.path.join(root, "pong_mixed"), epochs=[1])
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape
        (6, 2, ['Pong'], (1, 8, 8))
        >>> ds.data["next", "truncated"].reshape(-1).tolist()  # the file's end cuts the last episode
        [False, False, False, False, False, True]
        >>> ds.metadata.tasks[0].notes["runs"], ds.metadata.tasks[0].notes["epochs"]
        ([1], [1])
    """
    game_dir = Path(root) / game
    if not game_dir.is_dir():
        have = sorted(p.name for p in Path(root).iterdir()) if Path(root).is_dir() else []
        raise FileNotFoundError(f"no folder {game_dir}; {root} holds {have}.")

    def numbered(folder: Path, wanted) -> list[Path]:
        subs = sorted((p for p in folder.iterdir() if p.is_dir() and p.name.isdigit()), key=lambda p: int(p.name))
        return [p for p in subs if wanted is None or int(p.name) in set(wanted)]

    folders = [e for r in numbered(game_dir, runs) for e in numbered(r, epochs)]
    if not folders:
        raise FileNotFoundError(f"no [run]/[epoch] folders under {game_dir} match runs={runs}, epochs={epochs}.")
    task = TaskInfo(name=game, env=f"{game} (d4rl-atari)", behaviour_policy="DQN replay",
                    notes={"runs": [int(f.parent.name) for f in folders], "epochs": [int(f.name) for f in folders]})
    return import_dqn_replay(folders, path, task=task, **kwargs)
