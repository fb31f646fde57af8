"""Reading and writing the memmap TensorDict folders of a dataset without trusting them.

A dataset is shared between people, so opening one must never run code, never write to it
and never reach outside its folder. :func:`read_memmap` checks a folder's ``meta.json``
tree before anything is mapped: every entry must be a tensor (of a plain dtype) or a nested
TensorDict; every file must lie inside the dataset folder (a symbolic link leaving it is
refused) and have exactly the size its metadata gives. Only then is the folder mapped, by
tensordict's ``load_memmap`` in copy-on-write mode (``mode="r"``: an in-place write stays
in this process's memory) with pickle refused (``allow_pickle=False``).

:func:`write_memmap` writes parts into a new folder through a hidden temporary name and a
rename, after checking the free space and reserving the files' blocks (so a full disk is an
error message, not a ``SIGBUS`` on a sparse memory map), and records each file's size and
SHA-256 in ``manifest.json``; :func:`verify_manifest` compares them.
"""

from __future__ import annotations

import errno
import hashlib
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

from ..errors import DatasetError, NoSpaceError, UnsafeFileError
from ..files import BadFileError, read_json, strict_json

__all__ = [
    "MANIFEST",
    "check_free_space",
    "check_inside",
    "check_key",
    "file_digest",
    "no_space_error",
    "read_memmap",
    "umask_mode",
    "verify_manifest",
    "write_atomic",
    "write_memmap",
]

MANIFEST = "manifest.json"
META = "meta.json"
_CLASS = "tensordict:TensorDict"
#: the dtypes a dataset entry may have (by the names tensordict writes in meta.json)
_DTYPES = {
    str(d): d
    for d in (
        torch.uint8, torch.int8, torch.int16, torch.int32, torch.int64, torch.bool,
        torch.float16, torch.bfloat16, torch.float32, torch.float64,
    )
}
#: the longest dataset key: ``<key>.memmap`` must fit a file name (255 bytes)
_KEY_LENGTH = 200
_KEY_CHARS = frozenset("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_-.")
#: the entries of a meta.json that describe the folder, not a key
_RESERVED = frozenset(("_type", "_class", "_format_version", "_names", "shape", "device"))
#: room left free beyond what a write needs, for the metadata files around it
_MARGIN = 4 << 20


def check_key(key: str) -> str:
    """``key`` if it is a safe dataset key (letters, digits, ``_ - .``; it names a file)."""
    if not isinstance(key, str) or not key or key in (".", "..") or not set(key) <= _KEY_CHARS:
        raise ValueError(f"dataset key {key!r} must be letters, digits, '_', '-' or '.' (it names a file); rename it.")
    if len(key) > _KEY_LENGTH:
        raise ValueError(f"dataset key {key[:40]!r}... is {len(key)} characters, more than the {_KEY_LENGTH} a key may have "
                         "(it names a file); rename it.")
    return key


def check_inside(path: str | os.PathLike, root: str | os.PathLike) -> Path:
    """``path`` resolved, refused when it (or a link on the way) leaves ``root``."""
    path, root = Path(path), Path(root).resolve()
    resolved = path.resolve()
    if not resolved.is_relative_to(root):
        raise UnsafeFileError(
            f"{path} leads to {resolved}, outside the dataset folder {root}; vep-torchrl reads only files "
            "inside it. Copy the file into the dataset instead of linking it."
        )
    return resolved


def _read_meta(directory: Path, root: Path) -> dict[str, Any]:
    path = directory / META
    if not path.exists():
        raise DatasetError(f"{path} is missing: {directory} is not a complete memmap folder (re-collect or restore it).")
    check_inside(path, root)
    try:
        meta = read_json(path, what="memmap folder's meta.json", fix="the dataset is damaged")
    except BadFileError as err:
        raise DatasetError(str(err)) from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{path} must hold a JSON object, got {type(meta).__name__}; the dataset is damaged.")
    return meta


def _check_device(where: Path, what: str, device: Any) -> None:
    if device not in (None, "cpu"):  # tensordict would move the files there as it maps them
        raise DatasetError(f"{where}: {what} is {device!r}; dataset files are mapped on the CPU: set it to \"cpu\" (or "
                           "remove it).")


def _check_tree(directory: Path, root: Path, prefix: tuple[str, ...], rows: int | None) -> None:
    """Check one folder of the tree (and its nested folders), before anything is mapped."""
    meta = _read_meta(directory, root)
    where = directory / META
    if meta.get("_class", _CLASS) != _CLASS or "TensorDict" not in str(meta.get("_type", "TensorDict")):
        raise UnsafeFileError(
            f"{where} describes a {meta.get('_class') or meta.get('_type')}, not a plain TensorDict; "
            "vep-torchrl datasets hold only tensors."
        )
    shape = meta.get("shape")
    if not isinstance(shape, list) or not shape or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise DatasetError(f"{where} gives the batch size {shape!r}; a dataset folder is flat, [N] frames.")
    _check_device(where, "field 'device'", meta.get("device"))
    n = shape[0]
    if rows is not None and n != rows:
        raise DatasetError(f"{where} holds {n} rows where its parent holds {rows}; the dataset is damaged.")
    for key, entry in meta.items():
        if key in _RESERVED:
            continue
        name = "/".join((*prefix, key))
        check_key(key)
        if not isinstance(entry, dict):
            raise DatasetError(f"{where}: entry {name!r} is {entry!r}, not a tensor description.")
        kind = entry.get("type")
        if kind == "TensorDict":
            _check_tree(directory / key, root, (*prefix, key), n)
            continue
        if kind is not None or "dtype" not in entry:
            raise UnsafeFileError(
                f"{where}: entry {name!r} is a {kind or 'non-tensor entry'}, which vep-torchrl datasets do not hold "
                "(loading it could unpickle code); remove it, or rebuild the dataset from its tensors."
            )
        _check_device(where, f"entry {name!r}: field 'device'", entry.get("device"))
        dtype = _DTYPES.get(entry["dtype"])
        dims = entry.get("shape")
        if dtype is None:
            raise DatasetError(f"{where}: entry {name!r} has dtype {entry['dtype']!r}; datasets hold {sorted(_DTYPES)}.")
        if entry.get("is_nested") or not isinstance(dims, list) or not all(isinstance(d, int) and d >= 0 for d in dims):
            raise DatasetError(f"{where}: entry {name!r} has shape {dims!r}; datasets hold dense tensors.")
        if not dims or dims[0] != n:
            raise DatasetError(f"{where}: entry {name!r} has shape {dims} for {n} rows; the dataset is damaged.")
        file = directory / f"{key}.memmap"
        if not file.exists() and not file.is_symlink():
            raise DatasetError(f"{file} is missing ({name}, {dims} {entry['dtype']}); re-collect or restore the dataset.")
        resolved = check_inside(file, root)
        if not resolved.is_file():
            raise UnsafeFileError(f"{file} is not a regular file; the dataset is damaged.")
        want, have = math.prod(dims) * dtype.itemsize, resolved.stat().st_size
        if have != want:
            raise DatasetError(
                f"{file} is {have} bytes but its metadata says {want} ({name}: {dims} {entry['dtype']}); the file is "
                f"{'truncated' if have < want else 'longer than written'}: re-collect or restore the dataset."
            )


def read_memmap(directory: str | os.PathLike, *, root: str | os.PathLike | None = None) -> TensorDict:
    """The memmap TensorDict in ``directory``, checked (see the module doc) and mapped
    copy-on-write: reading it never runs code or writes a byte.

    ``root`` is the folder no file may leave (default: ``directory``).
    """
    directory = Path(directory)
    root = Path(root if root is not None else directory).resolve()
    _check_tree(directory, root, (), None)
    try:
        return TensorDict.load_memmap(directory, mode="r", allow_pickle=False)
    except Exception as err:  # what the checks above cannot foresee: whatever the bytes, the folder is named
        raise DatasetError(f"{directory} cannot be mapped ({type(err).__name__}: {err}); the dataset is damaged: "
                           "re-collect or restore it.") from err


def file_digest(path: Path, block: int = 8 << 20) -> str:
    """The SHA-256 of a file, read in blocks."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            digest.update(chunk)
    return digest.hexdigest()


def _manifest_files(directory: Path) -> list[Path]:
    return sorted(p for p in directory.rglob("*") if p.is_file() and p.name != MANIFEST)


def verify_manifest(directory: str | os.PathLike, *, checksums: bool = True) -> list[str]:
    """What differs between ``directory``'s files and its ``manifest.json``: one line per
    missing, resized or (with ``checksums``, which reads every byte) altered file; an empty
    list when all match. A folder without a manifest (written before manifests existed)
    passes the size check and, with ``checksums``, gives one line saying so."""
    directory = Path(directory)
    path = directory / MANIFEST
    if not path.exists():
        return [f"{directory} has no {MANIFEST} (written by an older vep-torchrl): its checksums cannot be verified"] if checksums else []
    try:
        files = read_json(path, what="manifest")["files"]
        if not isinstance(files, dict) or not all(isinstance(r, dict) for r in files.values()):
            raise TypeError("'files' is not a mapping of file records")
    except BadFileError as err:
        return [str(err)]
    except (KeyError, TypeError) as err:
        return [f"{path} is damaged ({err})"]
    problems = []
    for name, record in sorted(files.items()):
        file = directory / name
        if not file.resolve().is_relative_to(directory.resolve()):  # never read (hash) a file outside the folder
            problems.append(f"{path} names {str(name)[:80]!r}, which is outside {directory}")
        elif not file.is_file():
            problems.append(f"{file} is missing")
        elif file.stat().st_size != record["bytes"]:
            problems.append(f"{file} is {file.stat().st_size} bytes, {record['bytes']} when written")
        elif checksums and file_digest(file) != record["sha256"]:
            problems.append(f"{file} has changed since it was written (SHA-256 mismatch)")
    return problems


def _mount_point(path: Path) -> Path:
    path = path.resolve()
    while not path.exists():
        path = path.parent
    while not os.path.ismount(path):
        path = path.parent
    return path


def no_space_error(where: str | os.PathLike, detail: str = "") -> NoSpaceError:
    """The one documented line for a full disk: ``no space left on MOUNT<detail>; nothing
    committed was lost: free some space and run it again (...)``."""
    return NoSpaceError(
        errno.ENOSPC,
        f"no space left on {_mount_point(Path(where))}{detail}; nothing committed was lost: free some space and run it "
        "again (--resume continues a collection or a run)",
    )


def check_free_space(directory: str | os.PathLike, needed: int) -> None:
    """Raise :class:`NoSpaceError` unless ``directory``'s file system has ``needed`` bytes
    (plus a margin) free."""
    directory = Path(directory)
    probe = directory
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    if free < needed + _MARGIN:
        raise no_space_error(probe, f": needed {math.ceil((needed + _MARGIN) / 2**20)} MB, free {free // 2**20} MB")


def umask_mode(*, folder: bool = False) -> int:
    """The mode ``open()`` (``0o666``) or ``mkdir()`` (``0o777``) gives a new file or folder
    under this process's umask: ``0o644`` / ``0o755`` under the usual ``0o022``."""
    try:  # Linux names the umask without changing it (os.umask would, for a moment, for every thread)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                umask = int(line.split()[1], 8)
                break
        else:
            raise OSError
    except (OSError, ValueError):
        umask = os.umask(0o022)
        os.umask(umask)
    return (0o777 if folder else 0o666) & ~umask


def write_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves the old file or the new one, never
    half: a temporary file beside it (with the mode ``open()`` would give it under the
    umask), synced, then renamed into place. Its size is known first, so a full disk is
    the one :class:`NoSpaceError` line and the old file stays whole."""
    path = Path(path)
    check_free_space(path.parent, len(data))
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, umask_mode())  # mkstemp makes it 0600: readable by its writer alone
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(err, OSError) and err.errno == errno.ENOSPC and not isinstance(err, NoSpaceError):
            raise no_space_error(path.parent, f" while writing {path}") from err
        raise


def _reserve(directory: Path) -> None:
    """Allocate every file's blocks now: writing into a sparse memory map on a full disk
    kills the process with SIGBUS; ``posix_fallocate`` fails with ENOSPC instead."""
    if not hasattr(os, "posix_fallocate"):
        return
    for file in directory.rglob("*.memmap"):
        size = file.stat().st_size
        if size:
            fd = os.open(file, os.O_RDWR)
            try:
                os.posix_fallocate(fd, 0, size)
            finally:
                os.close(fd)


def write_memmap(
    parts: Sequence[TensorDict],
    directory: str | os.PathLike,
    *,
    files: Mapping[str, Any] | None = None,
    adjust: Callable[[int, TensorDict], TensorDict] | None = None,
) -> dict[str, dict[str, Any]]:
    """Concatenate ``parts`` into a new memmap folder ``directory``, part by part (memory
    stays bounded), with ``files`` (name -> JSON object) written beside them and a
    ``manifest.json`` of every file's size and SHA-256; returns the manifest's records.

    ``adjust(i, part)`` may replace a part's small entries on the way (e.g. renumbered
    episodes). The folder appears complete, through a rename, or not at all; a full disk
    raises :class:`NoSpaceError` before anything is renamed into place.
    """
    directory = Path(directory)
    if directory.exists():
        raise FileExistsError(f"{directory} already exists.")
    tmp = directory.with_name(f".tmp_{directory.name}")
    if tmp.exists():
        shutil.rmtree(tmp)
    for key in parts[0].keys(True, True):
        for part in (key if isinstance(key, tuple) else (key,)):
            check_key(part)
    total = sum(p.numel() for p in parts)
    row_bytes = sum(v.element_size() * math.prod(v.shape[1:]) for v in parts[0].values(True, True))
    check_free_space(directory.parent, total * row_bytes)
    try:
        out = parts[0][:1].expand(total).memmap_like(tmp, num_threads=0)
        _reserve(tmp)
        start = 0
        for i, p in enumerate(parts):
            out[start : start + p.numel()] = adjust(i, p) if adjust is not None else p
            start += p.numel()
        del out
        for name, obj in (files or {}).items():
            (tmp / name).write_text(strict_json(obj, indent=2, sort_keys=True))
        records = {str(f.relative_to(tmp)): {"bytes": f.stat().st_size, "sha256": file_digest(f)} for f in _manifest_files(tmp)}
        (tmp / MANIFEST).write_text(strict_json({"files": records}, indent=2, sort_keys=True))
    except OSError as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if err.errno == errno.ENOSPC:
            raise no_space_error(directory.parent, f" while writing {directory}") from err
        raise
    os.rename(tmp, directory)
    return records
