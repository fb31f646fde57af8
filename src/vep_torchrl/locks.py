"""Exclusive locks on run and dataset folders, so two processes never write one folder.

The lock is ``FOLDER/.lock``, held with ``flock`` for as long as the writer runs and
holding the holder's pid, host and start time for the message a second process gets. The
kernel drops a ``flock`` when its process dies, so the lock of a killed process is stale by
construction and is simply taken over. Where ``flock`` is not supported (some network file
systems) the pid decides: a lock whose process no longer runs on this host is taken over.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import stat
import time
from collections.abc import Callable
from pathlib import Path

from .errors import RunLockedError
from .files import file_kind, read_bytes_bounded

try:
    import fcntl
except ImportError:  # Windows: the pid rule alone
    fcntl = None

__all__ = ["LOCK_FILE", "FolderLock", "claim", "exclusive_over_readers", "folder_entries", "hold_shared", "other_files"]

LOCK_FILE = ".lock"
#: the most a lock file may hold (it holds a pid, a host and a time)
MAX_LOCK_BYTES = 64 << 10
#: how lock and metadata files are opened: never blocking (a named pipe), never a terminal
_OPEN = os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # it exists, under another user
        return True
    return True


class FolderLock:
    """An exclusive lock on ``folder`` (created if missing); a context manager.

    Args:
        folder: the run or dataset folder.
        what: what the folder is, for the message (``"run_dir"``, ``"dataset"``).
    """

    def __init__(self, folder: str | os.PathLike, what: str = "run_dir"):
        self.folder = Path(folder)
        self.what = what
        self._fd: int | None = None
        #: whether :meth:`acquire` made the folder (so that a run failing before it began can remove it)
        self.created = False

    @property
    def held(self) -> bool:
        return self._fd is not None

    def _holder(self) -> dict:
        try:
            text = read_bytes_bounded(self.folder / LOCK_FILE, what="lock file", max_bytes=MAX_LOCK_BYTES)
            holder = json.loads(text or b"{}")
        except (OSError, ValueError, RecursionError):
            return {}
        return holder if isinstance(holder, dict) else {}

    def _refuse(self, holder: dict) -> RunLockedError:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(holder.get("started", 0))) if holder.get("started") else "?"
        return RunLockedError(
            f"{self.folder} is in use by process {holder.get('pid', '?')} on {holder.get('host', '?')} (since {since}): "
            f"wait for it to finish, or choose another {self.what}."
        )

    def check_free(self) -> None:
        """Raise :class:`RunLockedError`, naming the holder, when another live process holds
        the lock; reads only (no folder or file is made), so a command can say "in use"
        before it judges what the folder holds."""
        if self.held:
            return
        try:
            fd = os.open(self.folder / LOCK_FILE, os.O_RDONLY | _OPEN)
        except OSError:
            return  # no lock file: no one holds it
        try:
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)  # dropped when fd closes
                    return
                except OSError as err:
                    if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                        raise self._refuse(self._holder()) from None
            holder = self._holder()  # flock unsupported here: the pid rule
            if holder.get("host") == socket.gethostname() and holder.get("pid") not in (None, os.getpid()) and _alive(int(holder["pid"])):
                raise self._refuse(holder)
        finally:
            os.close(fd)

    def acquire(self) -> FolderLock:
        if self.held:
            return self
        created = not self.folder.exists()
        self.folder.mkdir(parents=True, exist_ok=True)
        lock_file = self.folder / LOCK_FILE
        try:  # never through a link: truncating it would empty the file it leads to
            fd = os.open(lock_file, os.O_RDWR | os.O_CREAT | _OPEN | getattr(os, "O_NOFOLLOW", 0), 0o666)  # the umask's mode
        except OSError as err:
            if created:
                self.folder.rmdir()
            if lock_file.is_symlink():
                raise FileExistsError(f"{lock_file} is a symbolic link (to {os.readlink(lock_file)}): vep-torchrl writes its "
                                      "lock only into a file of its own; remove the link (nothing was changed).") from None
            raise err
        try:
            mode = os.fstat(fd).st_mode
            if not stat.S_ISREG(mode):
                raise FileExistsError(f"{lock_file} is {file_kind(mode)}, not the lock file vep-torchrl writes: remove it "
                                      "(nothing was changed).")
            locked = False
            if fcntl is not None:
                try:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    locked = True
                except OSError as err:
                    if err.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                        raise self._refuse(self._holder()) from None
                    # flock unsupported here: fall back to the pid rule below
            if not locked:
                holder = self._holder()
                if holder.get("host") == socket.gethostname() and holder.get("pid") not in (None, os.getpid()) and _alive(int(holder["pid"])):
                    raise self._refuse(holder)
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}).encode(), 0)
        except BaseException:
            os.close(fd)
            if created:
                lock_file.unlink(missing_ok=True)
                self.folder.rmdir()
            raise
        self._fd = fd
        self.created = created
        return self

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):
            os.ftruncate(fd, 0)  # no holder named: a reader of the file sees it free
        os.close(fd)  # closing the descriptor drops the flock

    def give_back(self) -> None:
        """Release the lock of a command that was refused or failed before writing: the
        lock, its file, and the folder itself if :meth:`acquire` made it and it is empty."""
        self.release()
        (self.folder / LOCK_FILE).unlink(missing_ok=True)
        if self.created and self.folder.is_dir() and not any(self.folder.iterdir()):
            self.folder.rmdir()

    def __enter__(self) -> FolderLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()

    def __del__(self) -> None:
        self.release()


def folder_entries(folder: str | os.PathLike) -> list[str]:
    """The names in ``folder`` other than its lock file, sorted; ``[]`` for a folder that
    does not exist."""
    folder = Path(folder)
    return sorted(p.name for p in folder.iterdir() if p.name != LOCK_FILE) if folder.is_dir() else []


def other_files(entries: list[str]) -> str:
    """``"other files (a, b, c, d, ...)"``: what a folder holds, for a refusal."""
    return f"other files ({', '.join(entries[:4])}{', ...' if len(entries) > 4 else ''})"


def claim(folder: str | os.PathLike, what: str, check: Callable[[], None]) -> FolderLock:
    """Lock ``folder`` for a writer (creating it) once ``check()`` allows it: a folder
    another process holds is refused as in use first, then ``check()`` runs before anything
    is made, and again under the lock (no one else can change the folder then). On a
    refusal the folder is left as it was found: no lock file, and no folder where there
    was none. Returns the held lock. What run and dataset folders share
    (:func:`vep_torchrl.runs.open_run_dir`, :class:`vep_torchrl.data.OfflineDatasetWriter`)."""
    FolderLock(folder, what).check_free()
    check()
    lock = FolderLock(folder, what).acquire()
    try:
        check()
    except BaseException:
        lock.give_back()
        raise
    return lock


#: this process's shared locks on files that readers hold, by (device, inode): [fd, readers]
_READERS: dict[tuple[int, int], list[int]] = {}


def _readers_of(fd: int) -> list[int]:
    """The pids that hold a shared ``flock`` on ``fd``'s file (from ``/proc/locks``, where
    the system has one), this process aside."""
    inode = os.fstat(fd).st_ino
    try:
        lines = Path("/proc/locks").read_text().splitlines()
    except OSError:
        return []
    pids = {int(f[4]) for f in (line.split() for line in lines)
            if len(f) > 5 and f[1] == "FLOCK" and f[3] == "READ" and f[5].rsplit(":", 1)[-1] == str(inode)}
    return sorted(pids - {os.getpid()})


def hold_shared(file: str | os.PathLike, *, wait: float = 60.0):
    """Hold a shared ``flock`` on ``file`` for as long as the returned ``release`` is not
    called (a reader of a dataset holds one on its ``metadata.json``): writers that take
    :func:`exclusive_over_readers` on it are refused meanwhile. Opened read-only, so reading
    still writes nothing. One descriptor per file and process, shared by its readers; while
    a writer holds the file it waits up to ``wait`` seconds, then reads on unlocked (as on
    file systems without ``flock``). Returns ``None`` when no lock could be taken."""
    if fcntl is None:
        return None
    try:
        fd = os.open(file, os.O_RDONLY | _OPEN)
    except OSError:
        return None
    if not stat.S_ISREG(os.fstat(fd).st_mode):  # a named pipe or a device: the reader refuses it
        os.close(fd)
        return None
    key = (os.fstat(fd).st_dev, os.fstat(fd).st_ino)
    if key in _READERS:
        os.close(fd)
        _READERS[key][1] += 1
    else:
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                break
            except OSError as err:
                if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN) or time.monotonic() > deadline:
                    os.close(fd)
                    return None
                time.sleep(0.05)
        _READERS[key] = [fd, 1]
    released = False

    def release() -> None:
        nonlocal released
        if released or key not in _READERS:
            return
        released = True
        _READERS[key][1] -= 1
        if _READERS[key][1] == 0:
            os.close(_READERS.pop(key)[0])  # closing drops the lock

    return release


@contextlib.contextmanager
def exclusive_over_readers(file: str | os.PathLike, what: str):
    """Hold an exclusive ``flock`` on ``file`` inside the block, refusing at once with
    :class:`RunLockedError` (naming the readers' pids) while another process reads ``what``
    (holds :func:`hold_shared` on it). This process's own readers do not count: their lock
    is the one taken over, and given back after."""
    if fcntl is None:
        yield
        return
    try:
        fd = os.open(file, os.O_RDONLY | _OPEN)
    except OSError:
        yield
        return
    key = (os.fstat(fd).st_dev, os.fstat(fd).st_ino)
    if key in _READERS:  # flock is per open file: take over this process's shared one
        os.close(fd)
        fd = _READERS[key][0]
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            if err.errno not in (errno.EWOULDBLOCK, errno.EAGAIN):
                yield  # flock unsupported here
                return
            pids = _readers_of(fd)
            who = f"process(es) {', '.join(map(str, pids))}" if pids else "another process"
            raise RunLockedError(f"{what} is being read by {who} (a pretraining or evaluation): wait for it to finish, or "
                                 "copy the dataset and write there; nothing was changed.") from None
        yield
    finally:
        if key in _READERS:
            fcntl.flock(fd, fcntl.LOCK_SH)  # this process's readers read on
        else:
            os.close(fd)
