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
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.transforms import ObservationTransform

from ..data.schema import PIXELS
from .frames import GrayFrames, ResizeFrames

__all__ = ["FitFrames"]


class FitFrames(ObservationTransform):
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
        in_keys = [PIXELS] if in_keys is None else list(in_keys)
        out_keys = list(in_keys) if out_keys is None else list(out_keys)
        if len(in_keys) != len(out_keys):
            raise ValueError(f"in_keys {in_keys} and out_keys {out_keys} must pair up one to one.")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.shape, self.channels_last, self.mode = shape, channels_last, mode
        # a tuple, not attributes: the steps are helpers, not transforms of this one's parent
        self._ops = (GrayFrames(channels_last=False), ResizeFrames(height=shape[1], width=shape[2], mode=mode,
                                                                   channels_last=False))

    def _is_channels_last(self, frames: Sequence[int]) -> bool:
        if len(frames) < 3:
            raise ValueError(f"FitFrames takes frames of at least 3 dimensions, got shape {tuple(frames)}.")
        if self.channels_last is not None:
            return self.channels_last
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
        channels_last = self._is_channels_last(frames)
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

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tolerant = self.missing_tolerance
        self.set_missing_tolerance(True)  # a partial reset may carry no frames
        try:
            return self._call(tensordict_reset)
        finally:
            self.set_missing_tolerance(tolerant)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in observation_spec.keys(include_nested=True):
                raise KeyError(f"FitFrames reads {in_key!r}, which the env does not observe; its observations: "
                               f"{list(observation_spec.keys(True, True))}.")
            spec = observation_spec[in_key]
            shape = torch.Size([*spec.shape[:-3], *self.shape])
            if isinstance(spec, Bounded):
                # every step maps bounds to bounds (a permutation, non-negative weights, convex resizing)
                low, high = self._apply_transform(spec.space.low), self._apply_transform(spec.space.high)
                observation_spec[out_key] = Bounded(low=low, high=high, shape=shape, dtype=spec.dtype, device=spec.device)
            elif isinstance(spec, Unbounded):
                self.steps(spec.shape)  # refuses frames no step fits, when the spec is built
                observation_spec[out_key] = Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
            else:
                raise TypeError(f"FitFrames transforms image specs (Bounded or Unbounded); {in_key!r} is a "
                                f"{type(spec).__name__}.")
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(shape={self.shape}, in_keys={self.in_keys}, out_keys={self.out_keys}, "
                f"channels_last={self.channels_last}, mode={self.mode!r})")
