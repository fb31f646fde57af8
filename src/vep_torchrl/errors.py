"""The errors vep-torchrl raises on purpose, and what the ``vep`` command makes of them.

Bad input is a ``ValueError`` / ``KeyError`` / ``TypeError`` / ``FileNotFoundError`` /
``FileExistsError`` (the command exits 2: fix the config or the arguments). Problems found
while running are the classes below (the command exits 1). Every message names what is
wrong and what to do; none suggests loading untrusted files with pickle.
"""

from __future__ import annotations

__all__ = ["CheckpointError", "DatasetError", "NoSpaceError", "RunLockedError", "UnsafeFileError"]


class DatasetError(RuntimeError):
    """A dataset folder is damaged: a file is missing, has the wrong size or checksum."""


class UnsafeFileError(DatasetError):
    """A dataset or run folder holds something that would run code or reach outside the
    folder (a pickled entry, a symbolic link leaving it); it is refused, never read."""


class CheckpointError(RuntimeError):
    """A checkpoint file is cut short or holds more than tensors and plain containers."""


class RunLockedError(RuntimeError):
    """Another live process holds the run or dataset folder's lock."""


class NoSpaceError(OSError):
    """The file system lacks the space a write needs; nothing committed was lost."""

    def __str__(self) -> str:  # the message alone, without OSError's "[Errno 28]"
        return str(self.strerror) if self.strerror is not None else super().__str__()
