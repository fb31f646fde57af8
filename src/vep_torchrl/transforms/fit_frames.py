"""Frames fitted to an encoder's input: layout, colour and size in one transform.

TorchRL's ``VIPTransform`` bundles the preprocessing its encoder needs; ``FitFrames`` is the
same for this package's encoders, built from the ``input_shape`` a checkpoint records, so
``encoder_transforms(path, preprocess=True)`` takes a gymnasium env's raw ``[210, 160, 3]``
frames. What it does depends on the frames it meets: the plan (move channels first, gray,
resize) is read from their shape, at spec time and again on each call (so it also works on
replay-buffer samples that never saw a spec).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict.utils import NestedKey

from .frames import GrayFrames, ResizeFrames, _FrameTransform

__all__ = ["FitFrames"]


class FitFrames(_FrameTransform):
    """Bring frames to ``shape`` (``[C, H, W]``): channels first, RGB to gray, resized.

    Args:
        shape: the encoder's ``input_shape``, ``(C, H, W)``.
        in_keys: the image entries (``["pixels"]``).
        out_keys: where the fitted frames go (default: ``in_keys``, in place).
        channels_last: ``True`` for ``[..., H, W, C]`` frames, ``False`` for ``[..., C, H, W]``;
            ``None`` (default) reads frames whose first trailing dimension has 1 or 3
            entries, or ``C``, as channels-first, else frames whose last one does (or is
            the smallest) as channels-last, else the smallest as the channels.
        mode: :class:`~vep_torchrl.ResizeFrames`' interpolation (``"bilinear"``, antialiased).

    The steps are :class:`~vep_torchrl.GrayFrames` (3 channels where the encoder takes 1)
    and :class:`~vep_torchrl.ResizeFrames`, each only where the frames need it; the dtype is
    kept (the package's encoders take uint8). Frames whose channels no step fits (4 where
    the encoder takes 3) are refused with both shapes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl.transforms import FitFrames
        >>> fit = FitFrames((1, 84, 84))
        >>> frames = torch.randint(0, 256, (2, 210, 160, 3), dtype=torch.uint8)  # gymnasium's layout
        >>> out = fit(TensorDict({"pixels": frames}, batch_size=[2]))
        >>> out["pixels"].shape, out["pixels"].dtype
        (torch.Size([2, 1, 84, 84]), torch.uint8)
        >>> fit.steps(frames.shape)
        ['channels first', 'GrayFrames', 'ResizeFrames(84, 84)']
    """

    def __init__(
        self,
        shape: Sequence[int],
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        channels_last: bool | None = None,
        mode: str = "bilinear",
    ):
        shape = tuple(int(v) for v in shape)
        if len(shape) != 3 or min(shape) < 1:
            raise ValueError(f"FitFrames takes the encoder's input shape (C, H, W), got {shape}.")
        super().__init__(in_keys, out_keys, channels_last)
        self.shape, self.mode = shape, mode
        # a tuple, not attributes: the steps are helpers, not transforms of this one's parent
        self._ops = (GrayFrames(channels_last=False), ResizeFrames(height=shape[1], width=shape[2], mode=mode,
                                                                   channels_last=False))

    def _guess_channels_last(self, frames: Sequence[int]) -> bool:
        first, last, c = frames[-3], frames[-1], self.shape[0]
        if first in (1, 3, c):
            return False
        if last in (1, 3, c) or last < min(first, frames[-2]):
            return True
        if first < min(frames[-2], last):
            return False
        raise ValueError(f"FitFrames cannot tell the channels of frames of shape {tuple(frames)} (the encoder takes "
                         f"{c}): give channels_last=True or False.")

    def steps(self, frames: Sequence[int]) -> list[str]:
        """What frames of shape ``frames`` go through, in order (empty: they fit already)."""
        channels_last = self._channel_dim(frames) == -1
        c, h, w = self.shape
        n, size = (frames[-1], tuple(frames[-3:-1])) if channels_last else (frames[-3], tuple(frames[-2:]))
        if n != c and not (n == 3 and c == 1):
            raise ValueError(f"the encoder takes frames of shape {self.shape} and these have {n} channels "
                             f"(shape {tuple(frames)}), which no grayscale or resize fits: build the env to render "
                             f"{c} channel(s), or pretrain an encoder on these frames.")
        out = ["channels first"] if channels_last else []
        if n != c:
            out.append("GrayFrames")
        if size != (h, w):
            out.append(f"ResizeFrames({h}, {w})")
        return out

    def _apply_transform(self, frames: torch.Tensor) -> torch.Tensor:
        steps = self.steps(frames.shape)
        gray, resize = self._ops
        if "channels first" in steps:
            frames = frames.movedim(-1, -3)
        if "GrayFrames" in steps:
            frames = gray._apply_transform(frames)
        if len(steps) and steps[-1].startswith("ResizeFrames"):
            frames = resize._apply_transform(frames)
        return frames.contiguous()

    def _out_shape(self, shape):
        self.steps(shape)  # refuses frames no step fits, when the spec is built
        return torch.Size([*shape[:-3], *self.shape])

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(shape={self.shape}, in_keys={self.in_keys}, out_keys={self.out_keys}, "
                f"channels_last={self.channels_last}, mode={self.mode!r})")
