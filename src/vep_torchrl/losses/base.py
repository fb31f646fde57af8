"""The common base of the pretraining losses: TorchRL ``LossModule`` s over sampled frames."""

from __future__ import annotations

import numbers
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from ..data.schema import PIXELS
from ..models.encoders import ImageEncoder

__all__ = ["EmbeddingLoss", "in_open_unit"]


def in_open_unit(x) -> bool:
    """Whether ``x`` is a real number (not a bool) in (0, 1): a valid value window ``v_thresh``."""
    return isinstance(x, numbers.Real) and not isinstance(x, bool) and 0.0 < x < 1.0


class EmbeddingLoss(LossModule):
    """Embeds a sampled batch with one encoder call; subclasses turn embeddings into losses.

    The batch comes from a sampler: ``[B, K]`` frames (``K = 3`` for triplets, 4 for VIP)
    or ``[B, S, 3]``. ``forward`` returns a TensorDict whose ``loss_*`` entries sum to the
    objective, plus detached diagnostics.

    A subclass writes ``forward``; :meth:`embed` reads the ``"pixels"`` entry (renamed with
    ``set_keys(pixels=...)``), checks the tuple size and encodes every frame in one call.

    Args:
        encoder: the module that maps ``[..., C, H, W]`` frames to ``[..., D]`` embeddings,
            usually an :class:`~vep_torchrl.models.ImageEncoder`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import EmbeddingLoss
        >>> class AlignLoss(EmbeddingLoss):
        ...     def forward(self, tensordict):
        ...         z = self.embed(tensordict, 3)  # [B, 3, D]
        ...         return TensorDict({"loss_align": (z[:, 0] - z[:, 1]).pow(2).sum(-1).mean()}, [])
        >>> loss = AlignLoss(torch.nn.Identity())  # the "pixels" here are the embeddings
        >>> batch = TensorDict({"pixels": torch.tensor([[[0.0, 0.0], [3.0, 4.0], [1.0, 1.0]]])}, [1, 3])
        >>> loss(batch)["loss_align"]  # ||(0, 0) - (3, 4)||^2
        tensor(25.)
        >>> loss(batch[:, :2])
        Traceback (most recent call last):
        ...
        ValueError: AlignLoss needs batches of 3-tuples ([B, 3] from its sampler), got batch size (1, 2).
    """

    @dataclass
    class _AcceptedKeys:
        pixels: NestedKey = PIXELS

    def __init__(self, encoder: ImageEncoder):
        super().__init__()
        self.encoder = encoder

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def embed(self, batch: TensorDictBase, tuple_size: int | None = None) -> torch.Tensor:
        """``[*batch, D]`` embeddings; checks that the last batch dimension is ``tuple_size``."""
        if tuple_size is not None and (batch.batch_dims < 2 or batch.batch_size[-1] != tuple_size):
            raise ValueError(
                f"{type(self).__name__} needs batches of {tuple_size}-tuples ([B, {tuple_size}] from its "
                f"sampler), got batch size {tuple(batch.batch_size)}."
            )
        return self.encoder(batch.get(self.tensor_keys.pixels))
