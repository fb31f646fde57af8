"""Reading the small files vep-torchrl keeps beside its data (JSON and YAML), bounded.

Every such file (``metadata.json``, ``meta.json``, manifests, ``chunk.json``, run and
checkpoint configs, metrics, summaries, lock files, YAML configs...) is read through
:func:`read_bytes_bounded`, :func:`read_text_bounded` or :func:`read_json`. Each opens the
file with ``O_NONBLOCK`` (a named pipe never blocks the reader), checks through ``fstat``
of that descriptor that it is a regular file within ``max_bytes`` before a byte is read,
and reads no more than ``max_bytes`` even if it grows meanwhile; :func:`read_json` also
bounds how deep the JSON nests. Every refusal is a :class:`BadFileError` naming the file
and what it should have been.
"""

from __future__ import annotations

import json
import math
import os
import stat
from pathlib import Path
from typing import Any

__all__ = [
    "MAX_JSON_BYTES",
    "MAX_JSON_DEPTH",
    "BadFileError",
    "check_regular_file",
    "file_kind",
    "finite_json",
    "read_bytes_bounded",
    "read_json",
    "read_text_bounded",
    "strict_json",
]

#: the largest JSON file read (the project's own are a few kB to a few MB)
MAX_JSON_BYTES = 64 << 20
#: the deepest a JSON file may nest (the project's own nest fewer than ten levels)
MAX_JSON_DEPTH = 100


class BadFileError(json.JSONDecodeError):
    """A file that is not what it should be: not a regular file (a folder, a named pipe, a
    device), larger than its bound, not UTF-8, not valid JSON or nested too deeply. A
    ``ValueError`` (bad input), and a ``json.JSONDecodeError`` for callers that catch those;
    its message names the file."""

    def __init__(self, message: str):
        ValueError.__init__(self, message)
        self.msg, self.doc, self.pos, self.lineno, self.colno = message, "", 0, 1, 1

    def __str__(self) -> str:
        return str(self.args[0])

    def __reduce__(self):
        return type(self), (self.args[0],)


def _size(n: int) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n} bytes" if unit == "bytes" else f"{n:.1f} {unit}"
        n /= 1024
    raise AssertionError


def file_kind(mode: int) -> str:
    """What a file of ``st_mode`` ``mode`` is, in words ("a folder", "a named pipe (FIFO)"...)."""
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe (FIFO)"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"), (stat.S_ISREG, "a regular file"),
                       (stat.S_ISLNK, "a symbolic link")):
        if test(mode):
            return name
    return "not a regular file"


def _fix(fix: str | None) -> str:
    return f": {fix}" if fix else ""


def _not_regular(path: Path, mode: int, what: str, fix: str | None) -> BadFileError:
    return BadFileError(f"{path} is {file_kind(mode)}, not a regular file: vep-torchrl reads its {what} only from a "
                        f"regular file{_fix(fix)}.")


def check_regular_file(path: str | os.PathLike, *, what: str = "file", fix: str | None = None) -> None:
    """Refuse ``path`` (links followed) unless it is a regular file, before a reader that
    cannot open it non-blocking (``gzip.open``) blocks on a named pipe or reads a device.

    Examples:
        >>> import os, tempfile
        >>> from vep_torchrl.files import check_regular_file
        >>> folder = tempfile.mkdtemp()
        >>> os.mkfifo(os.path.join(folder, "reward.gz"))
        >>> check_regular_file(os.path.join(folder, "reward.gz"), what="replay array")
        Traceback (most recent call last):
        ...
        vep_torchrl.files.BadFileError: /.../reward.gz is a named pipe (FIFO), not a regular file: vep-torchrl reads its replay array only from a regular file.
    """
    mode = os.stat(path).st_mode
    if not stat.S_ISREG(mode):
        raise _not_regular(Path(path), mode, what, fix)


def read_bytes_bounded(path: str | os.PathLike, *, what: str = "file", max_bytes: int = MAX_JSON_BYTES,
                       fix: str | None = None) -> bytes:
    """The bytes of ``path``, a regular file of at most ``max_bytes``; ``what`` names it in
    the messages ("dataset metadata"), ``fix`` says what to do. Opened non-blocking and
    checked by ``fstat`` of the open descriptor, so a named pipe, a device or a folder is
    refused at once, and a file too large before it is read. ``FileNotFoundError`` and
    other ``OSError`` pass through (they name the file)."""
    path = Path(path)
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except IsADirectoryError:
        raise BadFileError(f"{path} is a folder, not the {what} file it should be{_fix(fix)}.") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise _not_regular(path, info.st_mode, what, fix)
        if info.st_size > max_bytes:
            raise BadFileError(f"{path} is {_size(info.st_size)}, more than the {_size(max_bytes)} a {what} may take: it is "
                               f"not one vep-torchrl wrote{_fix(fix)}.")
        chunks, total = [], 0
        while total <= max_bytes:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > max_bytes:  # it grew as it was read
            raise BadFileError(f"{path} grew past the {_size(max_bytes)} a {what} may take as it was read{_fix(fix)}.")
        return b"".join(chunks)
    finally:
        os.close(fd)


def read_text_bounded(path: str | os.PathLike, *, what: str = "file", max_bytes: int = MAX_JSON_BYTES,
                      fix: str | None = None) -> str:
    """The UTF-8 text of ``path``, read by :func:`read_bytes_bounded`; text that is not
    UTF-8 is a :class:`BadFileError` naming the file and the byte."""
    data = read_bytes_bounded(path, what=what, max_bytes=max_bytes, fix=fix)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise BadFileError(f"{path} is not UTF-8 text ({err.reason} at byte {err.start}), so not a {what}{_fix(fix)}.") from None


def _depth(value: Any, limit: int) -> int:
    """How deep ``value`` nests (1 for a scalar), stopping past ``limit``; no recursion."""
    deepest, stack = 0, [(value, 1)]
    while stack:
        item, depth = stack.pop()
        deepest = max(deepest, depth)
        if deepest > limit:
            return deepest
        if isinstance(item, dict):
            stack.extend((v, depth + 1) for v in item.values())
        elif isinstance(item, list):
            stack.extend((v, depth + 1) for v in item)
    return deepest


def read_json(path: str | os.PathLike, *, what: str = "JSON file", max_bytes: int = MAX_JSON_BYTES,
              max_depth: int = MAX_JSON_DEPTH, fix: str | None = None) -> Any:
    """The JSON value in ``path``, read by :func:`read_text_bounded`; invalid JSON, or JSON
    nesting deeper than ``max_depth`` levels, is a :class:`BadFileError` naming the file.

    Examples:
        >>> import os, tempfile
        >>> from vep_torchrl.files import read_json
        >>> folder = tempfile.mkdtemp()
        >>> with open(os.path.join(folder, "a.json"), "w") as f:
        ...     _ = f.write('{"steps": [1, 2]}')
        >>> read_json(os.path.join(folder, "a.json"), what="run config")
        {'steps': [1, 2]}
        >>> os.mkfifo(os.path.join(folder, "pipe.json"))
        >>> read_json(os.path.join(folder, "pipe.json"), what="run config")
        Traceback (most recent call last):
        ...
        vep_torchrl.files.BadFileError: .../pipe.json is a named pipe (FIFO), not a regular file: vep-torchrl reads its run config only from a regular file.
    """
    text = read_text_bounded(path, what=what, max_bytes=max_bytes, fix=fix)
    try:
        value = json.loads(text)
    except RecursionError:
        raise BadFileError(f"{path} nests too deeply to read (more than {max_depth} levels), so not a {what}{_fix(fix)}.") from None
    except json.JSONDecodeError as err:
        raise BadFileError(f"{path} is not valid JSON ({err.msg}: line {err.lineno} column {err.colno}), so not a "
                           f"{what}{_fix(fix)}.") from None
    if _depth(value, max_depth) > max_depth:
        raise BadFileError(f"{path} nests deeper than {max_depth} levels, so not a {what}{_fix(fix)}.")
    return value


def finite_json(obj: Any) -> Any:
    """``obj`` with every NaN or infinite float (numpy's too) made ``None``: what
    :func:`strict_json` writes as ``null``, since ``NaN`` and ``Infinity`` are not JSON."""
    if isinstance(obj, float):  # numpy's float64 is one
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: finite_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_json(v) for v in obj]
    if type(obj).__module__ == "numpy" and hasattr(obj, "item") and getattr(obj, "ndim", 1) == 0:
        return finite_json(obj.item())
    return obj


def strict_json(obj: Any, **kwargs: Any) -> str:
    """``json.dumps(obj, **kwargs)`` as standard JSON: non-finite floats written as ``null``
    (:func:`finite_json`), and ``allow_nan=False``, so that no ``NaN`` or ``Infinity`` reaches
    a file (every JSON vep-torchrl writes goes through here)."""
    return json.dumps(finite_json(obj), allow_nan=False, **kwargs)
