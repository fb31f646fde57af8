"""The common base of the vep-torchrl samplers: an index built once, batches drawn from it.

Every sampler here needs a summary of the whole storage (sorted values, episode bounds)
that is too costly to rebuild per batch and must be rebuilt after every write. The base
class owns that life cycle; a subclass writes two methods:

- ``_build(data, storage)`` reads the flat ``[N]`` TensorDict of the storage (memory-mapped
  leaves are viewed, not read) and returns any index object;
- ``_draw(index, batch_size, generator)`` returns ``(index, info)`` like
  ``Sampler.sample``, drawing every random number from ``generator``.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data.replay_buffers import Sampler
from torchrl.data.replay_buffers.storages import Storage, TensorStorage

from ..data.schema import strict_json
from ..files import read_json

__all__ = ["IndexedSampler"]

_STATE_FILE = "sampler_state.json"


def _state_bytes(state: torch.Tensor) -> bytes:
    """A generator state (``uint8`` tensor) as bytes, to compare states cheaply."""
    return state.numpy().tobytes()


class IndexedSampler(Sampler):
    """Base class: caches an index over the storage and invalidates it on every write.

    The cache is keyed on the storage's identity, length and write revision (and on what
    :meth:`_cache_token` adds), so writes through the buffer (``extend``/``add``), writes
    from another process sharing the storage, ``rb.empty()`` and ``rb.loads()`` all trigger
    a rebuild on the next draw.

    Draws depend only on the storage and the configuration (``requires_shared_state`` is
    ``False``), so copies in ``DataLoader`` workers sample correctly. ``state_dict`` holds
    the running counters in :attr:`stats` and any drawn-ahead batches; ``dumps``/``loads``
    write them, with the configuration, as JSON.

    Args:
        draw_ahead: draw this many batches per call to ``_draw`` and serve them one by one.
            A batch costs a fixed number of array operations whatever its size, so this
            multiplies index-only throughput. The batches are the same i.i.d. draws; only
            the moment the generator is consumed changes. Served batches are discarded when
            the storage is written, the batch size changes, or the generator's state is not
            the one the sampler left (it was reseeded or drawn from elsewhere), so reseeding
            still reproduces. Used only with a generator of the sampler's own (the buffer's
            ``generator=``); with the global one every call draws one batch.

    Examples:
        A subclass writes ``_build`` (here: the rows of the rewarded frames) and ``_draw``
        (uniform among them, from the buffer's generator). The index is rebuilt after a
        write:

        >>> import torch
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from vep_torchrl import IndexedSampler, make_toy_dataset
        >>> class RewardedFrames(IndexedSampler):
        ...     def _build(self, data, storage):
        ...         return (data["next", "reward"].reshape(-1) > 0).nonzero().squeeze(-1)
        ...     def _draw(self, rows, batch_size, generator):
        ...         return rows[torch.randint(len(rows), (batch_size,), generator=generator)], {}
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> sampler = RewardedFrames()
        >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(1000), sampler=sampler, batch_size=8,
        ...                             generator=torch.Generator().manual_seed(0))
        >>> _ = rb.extend(data.data[:300])
        >>> batch = rb.sample()
        >>> batch.shape, bool((batch["next", "reward"] == 1).all())
        (torch.Size([8]), True)
        >>> rewarded = int((data.data["next", "reward"] > 0).sum())
        >>> _ = rb.extend(data.data[300:])
        >>> batch = rb.sample()
        >>> len(sampler.index_for(rb.storage)) == rewarded, bool((batch["next", "reward"] == 1).all())
        (True, True)
        >>> sampler.stats
        {'batches': 2, 'samples': 16, 'redraws': 0}
    """

    requires_shared_state = False

    def __init__(self, *, draw_ahead: int = 1) -> None:
        if int(draw_ahead) != draw_ahead or draw_ahead < 1:
            raise ValueError(f"draw_ahead must be an integer >= 1, got {draw_ahead!r}.")
        self.draw_ahead = int(draw_ahead)
        self._cache: tuple[tuple, Any] | None = None
        self._pool: dict[str, Any] | None = None
        self._lock = threading.Lock()
        self._pool_lock = threading.Lock()
        # batches and samples served; redraws happen when samples are drawn, possibly ahead
        self.stats: dict[str, int] = {"batches": 0, "samples": 0, "redraws": 0}

    # -- for subclasses ---------------------------------------------------------------
    def _build(self, data: TensorDictBase, storage: Storage) -> Any:
        raise NotImplementedError(f"{type(self).__name__} must implement _build(data, storage) -> index, the summary "
                                  f"its draws read (IndexedSampler's contract, docs/extending.md).")

    def _draw(self, index: Any, batch_size: int, generator: torch.Generator | None) -> tuple[torch.Tensor, dict]:
        raise NotImplementedError(f"{type(self).__name__} must implement _draw(index, batch_size, generator) -> "
                                  f"(rows, info) (IndexedSampler's contract, docs/extending.md).")

    def _checked_draw(self, index: Any, batch_size: int, generator: torch.Generator | None) -> tuple[torch.Tensor, dict]:
        """``_draw``'s batch, refused with the broken part of the contract named (user samplers)."""
        out = self._draw(index, batch_size, generator)
        where = f"{type(self).__name__}._draw (IndexedSampler's contract, docs/extending.md)"
        if not (isinstance(out, tuple) and len(out) == 2 and isinstance(out[0], torch.Tensor) and isinstance(out[1], dict)):
            got = f"a tuple of {len(out)}" if isinstance(out, tuple) else type(out).__name__
            raise TypeError(f"{where} must return (rows, info): an integer tensor of storage rows [batch_size, ...] and a "
                            f"dict of tensors [batch_size, ...]; got {got}.")
        rows, info = out
        if rows.dtype.is_floating_point or rows.dtype in (torch.bool, torch.complex64, torch.complex128):
            raise TypeError(f"{where} returned rows of dtype {rows.dtype}: storage rows are integers (torch.long).")
        if rows.dim() == 0 or rows.shape[0] != batch_size:
            raise ValueError(f"{where} returned rows of shape {tuple(rows.shape)} for batch_size {batch_size}: the first "
                             f"dimension is the batch ([batch_size] frames, [batch_size, 3] triplets, ...).")
        for key, value in info.items():
            if not isinstance(value, torch.Tensor) or value.dim() == 0 or value.shape[0] != batch_size:
                shape = tuple(value.shape) if isinstance(value, torch.Tensor) else type(value).__name__
                raise ValueError(f"{where} returned info[{key!r}] of shape {shape}: each info entry is a tensor whose "
                                 f"first dimension is the batch ({batch_size}).")
        return rows, info

    def config(self) -> dict[str, Any]:
        """The constructor arguments, JSON-serialisable (recorded by ``dumps`` and runs)."""
        return {"draw_ahead": self.draw_ahead}

    # -- the Sampler interface ----------------------------------------------------------
    def sample(self, storage: Storage, batch_size: int) -> tuple[torch.Tensor, dict]:
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}.")
        index = self.index_for(storage)
        if self.draw_ahead == 1 or self._rng is None:
            # without a generator of its own the global one is shared with everything else,
            # so drawn-ahead batches would be discarded at every call
            out, info = self._checked_draw(index, batch_size, self._rng)
        else:
            with self._pool_lock:  # prefetching threads must not serve one batch twice
                out, info = self._from_pool(index, batch_size)
        self.stats["batches"] += 1
        self.stats["samples"] += batch_size
        return out, info

    def _from_pool(self, index: Any, batch_size: int) -> tuple[torch.Tensor, dict]:
        generator = self._rng if self._rng is not None else torch.default_generator
        pool = self._pool
        stale = (
            pool is None
            or pool["next"] >= self.draw_ahead
            or pool["batch_size"] != batch_size
            or (pool["index_of"] is not None and pool["index_of"] is not index)
            or _state_bytes(generator.get_state()) != pool["rng_bytes"]  # bytes: cheaper than torch.equal
        )
        if stale:
            out, info = self._checked_draw(index, batch_size * self.draw_ahead, self._rng)
            state = generator.get_state()
            pool = self._pool = {
                "index_of": index,
                "batch_size": batch_size,
                "next": 0,
                "index": out,
                "info": info,
                "rng_state": state,
                "rng_bytes": _state_bytes(state),
            }
        part = slice(pool["next"] * batch_size, (pool["next"] + 1) * batch_size)
        pool["next"] += 1
        return pool["index"][part], {k: v[part] for k, v in pool["info"].items()}

    def index_for(self, storage: Storage) -> Any:
        """The index over ``storage``, built on first use and after every write."""
        key = (id(storage), len(storage), getattr(storage, "_mutation_revision", None), self._cache_token(storage))
        cache = self._cache
        if cache is not None and cache[0] == key:
            return cache[1]
        with self._lock:  # prefetching threads must not build it twice
            if self._cache is None or self._cache[0] != key:
                self._cache = (key, self._build(self._storage_data(storage), storage))
            return self._cache[1]

    def _storage_data(self, storage: Storage) -> TensorDictBase:
        if not isinstance(storage, TensorStorage):
            raise TypeError(
                f"{type(self).__name__} needs a TensorStorage holding TensorDicts (TensorStorage, "
                f"LazyTensorStorage, LazyMemmapStorage), got {type(storage).__name__}."
            )
        if len(storage) == 0:
            raise RuntimeError("Cannot sample from an empty storage: write data to the buffer first.")
        if getattr(storage, "ndim", 1) != 1:
            raise ValueError(
                f"{type(self).__name__} needs a flat storage (ndim=1, one row per frame), got "
                f"ndim={storage.ndim}: store frames with LazyMemmapStorage(..., ndim=1)."
            )
        data = storage.get(slice(None))
        if not isinstance(data, TensorDictBase):
            raise TypeError(f"{type(self).__name__} needs TensorDict data in the storage, got {type(data).__name__}.")
        return data

    @staticmethod
    def _ring_cursor(storage: Storage) -> int | None:
        """The last row a full ring buffer wrote (older data follows it), else ``None``."""
        if len(storage) < storage.max_size:
            return None
        cursor = getattr(storage, "_last_cursor_index", None)
        if cursor is None:
            # TorchRL 0.15's TensorStorage.loads does not restore the storage's cursor; the
            # writer of the buffer it is attached to does restore its own.
            for buffer in getattr(storage, "_attached_entities", ()):
                writer_cursor = getattr(getattr(buffer, "_writer", None), "_cursor", None)
                if isinstance(writer_cursor, int):
                    return (writer_cursor - 1) % storage.max_size
        return cursor

    def _cache_token(self, storage: Storage) -> Any:
        """Extra state the index depends on, beyond the storage's writes (see subclasses)."""
        return None

    def _invalidate(self) -> None:
        self._cache = None
        self._pool = None

    def extend(self, index: torch.Tensor) -> None:
        self._invalidate()

    def add(self, index: int) -> None:
        self._invalidate()

    def _empty(self) -> None:
        self._invalidate()

    def state_dict(self) -> dict[str, Any]:
        state: dict[str, Any] = {"stats": dict(self.stats)}
        pool = self._pool
        if pool is not None and pool["next"] < self.draw_ahead:
            # the undrawn batches, so that a resumed run serves what an uninterrupted one would
            state["pool"] = {
                "batch_size": pool["batch_size"],
                "next": pool["next"],
                "index": pool["index"].tolist(),
                "info": {k: v.tolist() for k, v in pool["info"].items()},
                "info_dtype": {k: str(v.dtype).removeprefix("torch.") for k, v in pool["info"].items()},
                "rng_state": pool["rng_state"].tolist(),
            }
        return state

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.stats.update({k: int(v) for k, v in state_dict.get("stats", {}).items()})
        self._invalidate()
        pool = state_dict.get("pool")
        if pool is not None:
            self._pool = {
                "index_of": None,  # valid for the next index built (the restored storage)
                "batch_size": int(pool["batch_size"]),
                "next": int(pool["next"]),
                "index": torch.tensor(pool["index"], dtype=torch.long),
                "info": {k: torch.tensor(v, dtype=getattr(torch, pool["info_dtype"][k])) for k, v in pool["info"].items()},
                "rng_state": torch.tensor(pool["rng_state"], dtype=torch.uint8),
            }
            self._pool["rng_bytes"] = _state_bytes(self._pool["rng_state"])

    def dumps(self, path) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        payload = {"class": type(self).__name__, "config": self.config(), "state": self.state_dict()}
        (path / _STATE_FILE).write_text(strict_json(payload, indent=2))

    def loads(self, path) -> None:
        file = Path(path) / _STATE_FILE
        if not file.exists():
            raise FileNotFoundError(f"no sampler state at {file}: was it written by {type(self).__name__}.dumps?")
        payload = read_json(file, what="sampler state")
        if payload.get("class") != type(self).__name__:
            raise ValueError(f"{file} holds the state of a {payload.get('class')}, not of a {type(self).__name__}.")
        if payload.get("config") != json.loads(json.dumps(self.config())):
            raise ValueError(
                f"{file} was written by a {type(self).__name__} configured as {payload.get('config')}; "
                f"this one is configured as {self.config()}. Build the sampler with the saved configuration."
            )
        self.load_state_dict(payload["state"])

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_cache"] = None
        state["_pool"] = None
        state["_lock"] = None
        state["_pool_lock"] = None
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()
        self._pool_lock = threading.Lock()

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.config().items())
        return f"{type(self).__name__}({args})"
