"""The shared base of samplers that transform another sampler's draws."""

from __future__ import annotations

from typing import Any

import torch
from torchrl.data.replay_buffers import Sampler

__all__ = ["SamplerWrapper"]


class SamplerWrapper(Sampler):
    """A sampler that draws through ``self.sampler`` and keeps its life cycle.

    Writes (``extend``, ``add``, ``_empty``), state (``state_dict``, ``dumps``), the
    buffer's generator (``_rng``) and unknown attributes (``config``, ``stats``, ...) all
    reach the wrapped sampler, so wrapping changes neither its draws nor its checkpoints.
    Subclasses implement ``sample`` and :meth:`_invalidate` (drop what they derived from
    the storage).

    Args:
        sampler: the sampler that draws.

    Examples:
        A wrapper that swaps the anchor and positive of a triplet sampler's draws:

        >>> import torch
        >>> from vep_torchrl import SamplerWrapper, ValueTripletSampler, make_toy_dataset
        >>> class SwapRoles(SamplerWrapper):
        ...     def sample(self, storage, batch_size):
        ...         index, info = self.sampler.sample(storage, batch_size)
        ...         return index[:, [1, 0, 2]], info
        >>> data = make_toy_dataset(num_tasks=2, episodes_per_task=5)
        >>> data = data.add_values(gamma=0.95, reset_on_reward=True)
        >>> sampler = SwapRoles(ValueTripletSampler(v_thresh=0.1))
        >>> rb = data.as_replay_buffer(sampler, batch_size=32, generator=torch.Generator().manual_seed(0))
        >>> batch = rb.sample()
        >>> plain = data.as_replay_buffer(ValueTripletSampler(v_thresh=0.1), batch_size=32,
        ...                               generator=torch.Generator().manual_seed(0)).sample()
        >>> torch.equal(batch["index"], plain["index"][:, [1, 0, 2]])  # the same draws, roles swapped
        True
        >>> sampler.v_thresh, sampler.stats  # the wrapped sampler's attributes
        (0.1, {'batches': 1, 'samples': 32, 'redraws': 0})
    """

    _own = ("sampler",)  # attributes never looked up on the wrapped sampler

    def __init__(self, sampler: Sampler):
        super().__init__()
        self.sampler = sampler

    def _invalidate(self) -> None:
        """Forget what was derived from the storage (it was written)."""

    def extend(self, index: torch.Tensor) -> None:
        self._invalidate()
        self.sampler.extend(index)

    def add(self, index: int) -> None:
        self._invalidate()
        self.sampler.add(index)

    def _empty(self) -> None:
        self._invalidate()
        self.sampler._empty()

    def state_dict(self) -> dict[str, Any]:
        return self.sampler.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.sampler.load_state_dict(state_dict)

    def dumps(self, path) -> None:
        self.sampler.dumps(path)

    def loads(self, path) -> None:
        self.sampler.loads(path)

    @property
    def _rng(self):
        return getattr(self.sampler, "_rng", None)

    @_rng.setter
    def _rng(self, value) -> None:  # the buffer hands its generator to the sampler that draws
        self.sampler._rng = value

    def __getattr__(self, name: str):  # the wrapped sampler's config, stats, ...
        if name.startswith("__") or name in type(self)._own:
            raise AttributeError(name)
        return getattr(self.sampler, name)
