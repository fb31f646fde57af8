"""Draw from part of a storage: the rows left for training when episodes are held out."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from ..data.schema import PIXELS
from .wrapper import SamplerWrapper

__all__ = ["SubsetSampler"]


class SubsetSampler(SamplerWrapper):
    """``sampler``'s draws over the storage rows ``rows`` only.

    The wrapped sampler sees a storage of those rows that holds every entry but the images
    (``exclude``): samplers index values, tasks and episode bounds, never pixels, so the
    subset costs a copy of the small per-frame entries, not of the frames. Its indices (any
    shape) are mapped back to rows of the real storage, from which the buffer reads the
    pixels as usual. Keep whole episodes in storage order in ``rows`` so that episode-based
    samplers (TCN, VIP, SOM, the temporal VEP sampler) see intact episodes;
    :func:`~vep_torchrl.diagnostics.split_episodes` makes such a split.

    Args:
        sampler: the sampler that draws.
        rows: increasing storage rows to draw from.
        exclude: entries the wrapped sampler does not need.

    Examples:
        Hold out the last two episodes:

        >>> import torch
        >>> from vep_torchrl import SubsetSampler, TimeContrastiveSampler, make_toy_dataset
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> rows = (data.data["episode"] < 8).nonzero().squeeze(1)
        >>> sampler = SubsetSampler(TimeContrastiveSampler(d_thresh=2), rows)
        >>> rb = data.as_replay_buffer(sampler, batch_size=32, generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> batch.shape, bool((batch["episode"] < 8).all()), bool(torch.isin(batch["index"], rows).all())
        (torch.Size([32, 3]), True, True)
        >>> bool((batch["episode"] == batch["episode"][:, :1]).all())  # triplets stay in one episode
        True
    """

    _own = ("sampler", "rows", "exclude", "_subset")

    def __init__(self, sampler: Sampler, rows: torch.Tensor | Sequence[int], *, exclude: Sequence[NestedKey] = (PIXELS,)):
        super().__init__(sampler)
        rows = torch.as_tensor(rows, dtype=torch.long).reshape(-1)
        if rows.numel() == 0:
            raise ValueError("SubsetSampler needs at least one row to draw from, got none.")
        if rows[0] < 0 or (rows[1:] <= rows[:-1]).any():
            raise ValueError("SubsetSampler's rows must be distinct storage rows >= 0 in increasing (storage) order.")
        self.rows = rows
        self.exclude = list(exclude)
        self._subset: tuple[tuple, TensorStorage] | None = None

    def _invalidate(self) -> None:
        self._subset = None

    def subset_storage(self, storage: Storage) -> TensorStorage:
        """The storage the wrapped sampler draws from (built once per write of ``storage``)."""
        key = (id(storage), len(storage), getattr(storage, "_mutation_revision", None))
        if self._subset is None or self._subset[0] != key:
            if int(self.rows[-1]) >= len(storage):
                raise IndexError(f"SubsetSampler draws from row {int(self.rows[-1])} but the storage holds {len(storage)} rows.")
            data = storage.get(slice(None))
            self._subset = (key, TensorStorage(data.exclude(*self.exclude)[self.rows]))
        return self._subset[1]

    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        index, info = self.sampler.sample(self.subset_storage(storage), batch_size)
        return self.rows[torch.as_tensor(index)], info
