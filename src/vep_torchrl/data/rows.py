"""Row reads: integer-indexed rows of a dataset's memory-mapped tensors, read from their
files with positional reads instead of through the map (:func:`read_rows`), and the
``TensorStorage`` that reads a dataset's sampled images so (:class:`DatasetStorage`; why,
in :mod:`vep_torchrl.data.dataset` and docs/design.md, Performance targets)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import MemoryMappedTensor, TensorDictBase, is_tensor_collection
from torchrl.data import TensorStorage

from ..errors import DatasetError
from .schema import PIXELS

__all__ = ["DatasetStorage", "read_rows"]


def _row_file(tensor: torch.Tensor) -> tuple[str, int, int] | None:
    """``(file, byte offset of row 0, bytes per row)`` of a contiguous file-backed tensor
    (a :class:`MemoryMappedTensor` of a dataset folder), else ``None``."""
    filename = getattr(tensor, "filename", None) if isinstance(tensor, MemoryMappedTensor) else None
    if filename is None or tensor.ndim == 0 or not tensor.is_contiguous():
        return None
    size = tensor.element_size()
    return str(filename), tensor.storage_offset() * size, tensor[0].numel() * size


def _rows_or_none(index: Any) -> torch.Tensor | None:
    """``index`` as an integer row tensor, or ``None`` for what plain indexing handles
    (an int, a slice, a mask, a tuple of per-dimension indices, ``Ellipsis``)."""
    if isinstance(index, torch.Tensor):
        rows = index
    elif isinstance(index, (list, range)) or type(index).__module__ == "numpy":
        try:
            rows = torch.as_tensor(index)
        except (TypeError, ValueError, RuntimeError):
            return None
    else:
        return None
    if rows.dtype not in (torch.int64, torch.int32) or rows.ndim == 0:  # uint8 and bool index as masks
        return None
    return rows.long()


def read_rows(tensor: torch.Tensor, index: Any, *, file=None) -> torch.Tensor:
    """``tensor[index]`` for integer row indices of any shape, read from the file behind a
    memory-mapped ``tensor`` with positional reads (one per run of consecutive rows, in
    ``index`` order: a frame stack's rows are one read).

    The same values as indexing the map, without its page faults: nothing is mapped, so
    the process's resident set does not grow with the rows read, and each row costs a read
    of its own bytes instead of the kernel's read-around window. Tensors that are not
    contiguous file-backed maps (a dataset in memory) are indexed as usual. ``file``: an
    open binary file of ``tensor``'s (else it is opened for this call).

    The rows come from the file: an in-place write to a copy-on-write map
    (``OfflineDataset.load`` maps read-only) is not seen; datasets are never written in place.
    """
    where = _row_file(tensor)
    rows = _rows_or_none(index)
    if where is None or rows is None:
        return tensor[index]
    filename, base, row_bytes = where
    n, flat = tensor.shape[0], rows.reshape(-1)
    count = flat.numel()
    out = torch.empty((count, *tensor.shape[1:]), dtype=tensor.dtype)
    if count:
        if int(flat.min()) < -n or int(flat.max()) >= n:
            raise IndexError(f"row index out of range for a tensor of {n} rows.")
        flat = torch.where(flat < 0, flat + n, flat)
        raw = out.view(-1).view(torch.uint8).numpy()
        starts = torch.ones(count, dtype=torch.bool)
        starts[1:] = flat[1:] != flat[:-1] + 1
        first = starts.nonzero().squeeze(1)
        begins, first = flat[first].tolist(), first.tolist()
        with open(filename, "rb", buffering=0) if file is None else contextlib.nullcontext(file) as handle:
            fd = handle.fileno()
            for lo, hi, row in zip(first, [*first[1:], count], begins, strict=True):
                lo, hi, offset = lo * row_bytes, hi * row_bytes, base + row * row_bytes
                got = os.preadv(fd, [raw[lo:hi]], offset)
                while got < hi - lo:  # a read may return less than asked for
                    if got <= 0:
                        raise DatasetError(f"{filename} ends inside its row {(offset - base) // row_bytes}: "
                                           "the file was cut short after loading.")
                    lo, offset = lo + got, offset + got
                    got = os.preadv(fd, [raw[lo:hi]], offset)
    return out.reshape(*rows.shape, *tensor.shape[1:])


class DatasetStorage(TensorStorage):
    """The ``TensorStorage`` of an :class:`OfflineDataset`: integer-indexed batches read the
    image entries (``read_keys``) from their files with :func:`read_rows` and every other
    entry through the memory map, as a ``TensorStorage`` would.

    Slices and whole-storage reads (``storage.get(slice(None))``, what the samplers build
    their indices from) are the plain memory-mapped views. The files are opened when the
    storage is made (so a dataset folder moved or deleted afterwards still reads, as its
    maps do), again after unpickling and whenever an entry is replaced by another file.
    """

    def __init__(self, data: TensorDictBase, *, read_keys: Sequence[str] = (PIXELS,)):
        super().__init__(data)
        self.read_keys = tuple(read_keys)
        self._files: dict[str, tuple[str, Any]] = {}
        self._read_leaves()

    def _read_leaves(self) -> dict[str, tuple[torch.Tensor, Any]]:
        """The file-backed ``read_keys`` entries now in the storage, with their open files."""
        out = {}
        if not is_tensor_collection(self._storage):
            return out
        for key in self.read_keys:
            leaf = self._storage.get(key, None)
            where = _row_file(leaf) if isinstance(leaf, torch.Tensor) else None
            if where is None:
                continue
            known = self._files.get(key)
            if known is None or known[0] != where[0]:
                # open while the storage lives (closed when it is collected), as its map is
                known = self._files[key] = (where[0], open(where[0], "rb", buffering=0))  # noqa: SIM115
            out[key] = (leaf, known[1])
        return out

    def get(self, index: Any) -> Any:
        rows = _rows_or_none(index)
        if rows is None or len(self) != self._storage.shape[0]:
            return super().get(index)
        leaves = self._read_leaves()
        if not leaves:
            return super().get(index)
        out = self._storage.exclude(*leaves)[rows]
        for key, (leaf, file) in leaves.items():
            out.set(key, read_rows(leaf, rows, file=file))
        return out

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_files"] = {}
        return state
