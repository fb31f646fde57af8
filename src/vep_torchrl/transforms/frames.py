"""Torch-only image transforms for env pipelines: grayscale and resize, no torchvision.

``GymEnv("ALE/Pong-v5", from_pixels=True)`` observes uint8 ``[210, 160, 3]`` frames; the
encoders of this package take uint8 ``[1, 84, 84]``::

    TransformedEnv(env, Compose(
        ToTensorImage(from_int=False, dtype=torch.uint8),  # [210, 160, 3] -> [3, 210, 160], still uint8
        GrayFrames(),                                      # -> [1, 210, 160]
        ResizeFrames(84, 84),                              # -> [1, 84, 84]
        FrozenEncoder(encoder),
        CatFrames(N=4, dim=-1, in_keys=["embedding"], out_keys=["embedding_stack"]),
    ))

Both are TorchRL ``ObservationTransform`` s like ``GrayScale`` and ``Resize`` (which need
torchvision): explicit ``in_keys`` / ``out_keys`` (default ``["pixels"]``, in place), applied
at every reset and step, in ``forward`` (replay-buffer samples) and on any batch shape; the
observation spec keeps its kind (bounded or not), dtype, device and bounds, with the new
shape. Frames are ``[..., C, H, W]`` (as ``ToTensorImage`` leaves them) or channels-last
``[..., H, W, C]`` (as gymnasium renders them); the output keeps the input's layout and dtype.
Integer frames are computed in float32 and rounded back (uint8 in, uint8 out).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.data.tensor_specs import TensorSpec
from torchrl.envs.transforms import ObservationTransform

from ..data.schema import PIXELS

__all__ = ["LUMA_WEIGHTS", "GrayFrames", "ResizeFrames"]

#: ITU-R BT.601 luma weights of R, G and B (what ALE's grayscale frames and PIL's "L" use)
LUMA_WEIGHTS = (0.299, 0.587, 0.114)

# interpolation modes whose outputs are convex combinations (or copies) of input pixels, so
# that the resized bounds of a Bounded spec still bound the resized frames
_MODES = ("bilinear", "area", "nearest", "nearest-exact")


def _work_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float64 if dtype == torch.float64 else torch.float32


def _cast_back(frames: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``frames`` (float) as ``dtype``: integers rounded to nearest and clamped to their range."""
    if dtype.is_floating_point:
        return frames.to(dtype)
    if dtype == torch.bool:
        return frames.round() != 0
    info = torch.iinfo(dtype)
    return frames.round_().clamp_(info.min, info.max).to(dtype)


class _FrameTransform(ObservationTransform):
    """Shared plumbing: keys, reset, the channel layout and the spec update."""

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None,
        out_keys: Sequence[NestedKey] | None,
        channels_last: bool | None,
    ):
        in_keys = [PIXELS] if in_keys is None else list(in_keys)
        out_keys = list(in_keys) if out_keys is None else list(out_keys)
        if len(in_keys) != len(out_keys):
            raise ValueError(f"in_keys {in_keys} and out_keys {out_keys} must pair up one to one.")
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.channels_last = channels_last

    def _guess_channels_last(self, shape: torch.Size) -> bool:
        """The layout of frames whose trailing dimensions are ``shape[-3:]``, when not given."""
        raise NotImplementedError

    def _channel_dim(self, shape: Sequence[int]) -> int:
        """``-3`` for ``[..., C, H, W]`` frames, ``-1`` for ``[..., H, W, C]``."""
        if len(shape) < 3:
            raise ValueError(f"{type(self).__name__} takes frames of at least 3 dimensions ([..., C, H, W] or "
                             f"[..., H, W, C]), got shape {tuple(shape)}.")
        channels_last = self.channels_last
        if channels_last is None:
            channels_last = self._guess_channels_last(torch.Size(shape))
        return -1 if channels_last else -3

    def _out_shape(self, shape: torch.Size) -> torch.Size:
        raise NotImplementedError

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        tolerant = self.missing_tolerance
        self.set_missing_tolerance(True)  # a partial reset may carry no frames
        try:
            return self._call(tensordict_reset)
        finally:
            self.set_missing_tolerance(tolerant)

    def _frame_spec(self, spec: TensorSpec, key: NestedKey) -> TensorSpec:
        shape = self._out_shape(spec.shape)
        if isinstance(spec, Bounded):
            # both transforms are monotone with non-negative weights: bounds map to bounds
            low, high = self._apply_transform(spec.space.low), self._apply_transform(spec.space.high)
            return Bounded(low=low, high=high, shape=shape, dtype=spec.dtype, device=spec.device)
        if isinstance(spec, Unbounded):
            return Unbounded(shape=shape, dtype=spec.dtype, device=spec.device)
        raise TypeError(f"{type(self).__name__} transforms image specs (Bounded or Unbounded); {key!r} is a "
                        f"{type(spec).__name__}.")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in observation_spec.keys(include_nested=True):
                raise KeyError(f"{type(self).__name__} reads {in_key!r}, which the env does not observe; its "
                               f"observations: {list(observation_spec.keys(True, True))}.")
            observation_spec[out_key] = self._frame_spec(observation_spec[in_key], in_key)
        return observation_spec


class GrayFrames(_FrameTransform):
    """RGB frames to one luma channel, ``0.299 R + 0.587 G + 0.114 B`` (ITU-R BT.601).

    Args:
        in_keys: the RGB image entries (``["pixels"]``).
        out_keys: where the gray images go (default: ``in_keys``, in place).
        channels_last: ``False`` for ``[..., 3, H, W]`` frames, ``True`` for
            ``[..., H, W, 3]``; ``None`` (default) takes the dimension of size 3, ``-3``
            first (the layout ``ToTensorImage`` leaves).

    The output has one channel where the input had three (``[..., 1, H, W]`` or
    ``[..., H, W, 1]``) and the input's dtype: integer frames are rounded to the nearest
    level, which reproduces ALE's own ``obs_type="grayscale"`` frames exactly.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import GrayFrames
        >>> red_and_green = torch.zeros(2, 3, 1, 1, dtype=torch.uint8)  # two 1x1 RGB frames
        >>> red_and_green[0, 0] = red_and_green[1, 1] = 255
        >>> out = GrayFrames()(TensorDict({"pixels": red_and_green}, batch_size=[2]))
        >>> out["pixels"].shape, out["pixels"].dtype
        (torch.Size([2, 1, 1, 1]), torch.uint8)
        >>> out["pixels"].flatten().tolist(), [round(0.299 * 255), round(0.587 * 255)]
        ([76, 150], [76, 150])

        Channels-last frames (as gymnasium renders them), into another key:

        >>> rendered = TensorDict({"frame": torch.full((210, 160, 3), 100, dtype=torch.uint8)}, batch_size=[])
        >>> GrayFrames(in_keys=["frame"], out_keys=["gray"])(rendered)["gray"].shape
        torch.Size([210, 160, 1])
    """

    def __init__(
        self,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        *,
        channels_last: bool | None = None,
    ):
        super().__init__(in_keys, out_keys, channels_last)

    def _guess_channels_last(self, shape: torch.Size) -> bool:
        if shape[-3] == 3:
            return False
        if shape[-1] == 3:
            return True
        raise ValueError(f"GrayFrames takes RGB frames, [..., 3, H, W] or [..., H, W, 3], got shape {tuple(shape)}.")

    def _out_shape(self, shape: torch.Size) -> torch.Size:
        dim = self._channel_dim(shape)
        out = list(shape)
        out[dim] = 1
        return torch.Size(out)

    def _apply_transform(self, frames: torch.Tensor) -> torch.Tensor:
        dim = self._channel_dim(frames.shape)
        if frames.shape[dim] != 3:
            raise ValueError(f"GrayFrames takes 3 (RGB) channels on dimension {dim}, got shape {tuple(frames.shape)}.")
        work = _work_dtype(frames.dtype)
        weights = torch.tensor(LUMA_WEIGHTS, dtype=work, device=frames.device)
        if dim == -3:
            weights = weights.view(3, 1, 1)
        gray = (frames.to(work) * weights).sum(dim, keepdim=True)
        return _cast_back(gray, frames.dtype)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(in_keys={self.in_keys}, out_keys={self.out_keys}, channels_last={self.channels_last})"


def _resize_size(size: tuple, height, width, w, h) -> tuple:
    """``(height, width)`` from ResizeFrames' arguments; refuses the calls a reader of
    TorchRL's ``Resize(w, h)`` could misread."""
    if (w is not None or h is not None) and (height is not None or width is not None or size):
        raise ValueError("ResizeFrames takes its size as height= / width= (or one positional size), or as TorchRL "
                         "Resize's w= / h=, not both.")
    if w is not None or h is not None:
        return (w if h is None else h), (h if w is None else w)
    if len(size) > 2:
        raise ValueError(f"ResizeFrames takes one or two sizes, got {len(size)}: {size}.")
    if size and (height is not None or width is not None):
        raise ValueError("ResizeFrames takes a positional size or height= / width=, not both.")
    if len(size) == 2:
        if size[0] != size[1]:
            raise ValueError(f"ResizeFrames{size} is ambiguous: TorchRL's Resize reads two sizes as (w, h), this "
                             f"transform read them as (height, width). Name them: ResizeFrames(height={size[0]}, "
                             f"width={size[1]}) or ResizeFrames(w={size[1]}, h={size[0]}).")
        return size[0], size[1]
    if size:
        return size[0], size[0]
    if height is None and width is None:
        raise ValueError("ResizeFrames needs a size: ResizeFrames(84), or height= and width=.")
    return (width if height is None else height), (height if width is None else width)


class ResizeFrames(_FrameTransform):
    """Resize frames to ``height`` x ``width`` with ``torch.nn.functional.interpolate``.

    Args:
        size: one positional size for square frames (``ResizeFrames(84)``), or two equal
            ones. Two different positional sizes are refused: TorchRL's ``Resize`` reads
            them as ``(w, h)``, and a swap would transpose every frame silently; name them.
        height, width: the output height (rows) and width (columns); either defaults to
            the other.
        w, h: the same sizes under TorchRL ``Resize``'s names (``ResizeFrames(w=160, h=84)``),
            so that a pipeline can swap one transform for the other; not mixed with
            ``height`` / ``width``.
        mode: ``"bilinear"`` (default, with ``antialias``: a triangle filter as wide as the
            scale, what torchvision's and PIL's bilinear resize do, good for shrinking and
            enlarging), ``"area"`` (averages over source pixels; for shrinking),
            ``"nearest"`` or ``"nearest-exact"``. Modes that overshoot (bicubic) are not
            offered: every output pixel stays within the range of the input pixels, so the
            bounds of the spec stay true. ``interpolation`` is the same setting under
            TorchRL ``Resize``'s name.
        antialias: low-pass filter when shrinking (``bilinear`` only); default: on for
            ``bilinear``.
        channels_last: ``False`` for ``[..., C, H, W]``, ``True`` for ``[..., H, W, C]``;
            ``None`` (default) reads frames as channels-last when their last dimension is
            smaller than both others (``[210, 160, 3]``), else as ``[..., C, H, W]``.
        in_keys, out_keys: as in :class:`GrayFrames`.

    Any batch shape and channel count; the output keeps the input's dtype (integer frames
    are resized in float32 and rounded). With the default mode, Atari frames gray-scaled by
    :class:`GrayFrames` come out within a few levels of ale-py's own 84x84 preprocessing.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl.envs import Compose, TransformedEnv
        >>> from vep_torchrl import GrayFrames, ResizeFrames, ToyClimbEnv
        >>> env = TransformedEnv(ToyClimbEnv(0, size=36), ResizeFrames(16))
        >>> env.observation_spec["pixels"].shape, env.observation_spec["pixels"].dtype
        (torch.Size([1, 16, 16]), torch.uint8)
        >>> env.rollout(3)["next", "pixels"].shape
        torch.Size([3, 1, 16, 16])

        An Atari-sized RGB frame to the encoders' gray 84x84, on a TensorDict:

        >>> gen = torch.Generator().manual_seed(0)
        >>> frame = torch.randint(0, 256, (3, 210, 160), dtype=torch.uint8, generator=gen)
        >>> preprocess = Compose(GrayFrames(), ResizeFrames(84))
        >>> preprocess(TensorDict({"pixels": frame}, batch_size=[]))["pixels"].shape
        torch.Size([1, 84, 84])
        >>> ramp = torch.arange(16.0).reshape(1, 4, 4)
        >>> ResizeFrames(2, mode="area")(TensorDict({"pixels": ramp}, batch_size=[]))["pixels"]
        tensor([[[ 2.5000,  4.5000],
                 [10.5000, 12.5000]]])
        >>> ResizeFrames(84, 160)
        Traceback (most recent call last):
        ...
        ValueError: ResizeFrames(84, 160) is ambiguous: TorchRL's Resize reads two sizes as (w, h), ...
        >>> ResizeFrames(height=84, width=160).height, ResizeFrames(w=160, h=84).width
        (84, 160)
    """

    def __init__(
        self,
        *size: int,
        height: int | None = None,
        width: int | None = None,
        w: int | None = None,
        h: int | None = None,
        mode: str | None = None,
        interpolation: str | None = None,
        antialias: bool | None = None,
        channels_last: bool | None = None,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
    ):
        height, width = _resize_size(size, height, width, w, h)
        if mode is not None and interpolation is not None:
            raise ValueError("ResizeFrames takes mode or interpolation (TorchRL Resize's name for it), not both.")
        mode = mode or interpolation or "bilinear"
        for name, value in (("height", height), ("width", width)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ResizeFrames' {name} must be a positive integer, got {value!r}.")
        if mode not in _MODES:
            raise ValueError(f"ResizeFrames' mode must be one of {list(_MODES)}, got {mode!r}.")
        if antialias is None:
            antialias = mode == "bilinear"
        if antialias and mode != "bilinear":
            raise ValueError(f"antialias applies to mode='bilinear' only, not {mode!r}.")
        super().__init__(in_keys, out_keys, channels_last)
        self.height, self.width = int(height), int(width)
        self.mode = mode
        self.antialias = bool(antialias)

    def _guess_channels_last(self, shape: torch.Size) -> bool:
        return shape[-1] < min(shape[-3], shape[-2])

    def _out_shape(self, shape: torch.Size) -> torch.Size:
        if self._channel_dim(shape) == -3:
            return torch.Size([*shape[:-2], self.height, self.width])
        return torch.Size([*shape[:-3], self.height, self.width, shape[-1]])

    def _apply_transform(self, frames: torch.Tensor) -> torch.Tensor:
        channels_last = self._channel_dim(frames.shape) == -1
        x = frames.movedim(-1, -3) if channels_last else frames
        if tuple(x.shape[-2:]) == (self.height, self.width):
            return frames
        lead, chw = x.shape[:-3], x.shape[-3:]
        x = x.reshape(math.prod(lead), *chw).to(_work_dtype(frames.dtype))
        if self.mode == "bilinear":
            y = F.interpolate(x, size=(self.height, self.width), mode="bilinear", align_corners=False,
                              antialias=self.antialias)
        else:
            y = F.interpolate(x, size=(self.height, self.width), mode=self.mode)
        y = _cast_back(y, frames.dtype).reshape(*lead, chw[0], self.height, self.width)
        return y.movedim(-3, -1).contiguous() if channels_last else y

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(height={self.height}, width={self.width}, mode={self.mode!r}, "
                f"antialias={self.antialias}, in_keys={self.in_keys}, out_keys={self.out_keys})")
