"""Image encoders: uint8 frames in, embeddings out (docs/design.md, Models and checkpoints).

Every encoder scales pixels inside ``forward``, in one place, so that pretraining and RL
can never disagree about it (the authors' RL model forgot the 1/255 their pretraining
used). Inputs are ``[..., C, H, W]`` uint8 with any leading batch dimensions.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

__all__ = ["ENCODERS", "ConvEncoder", "DMCVBEncoder", "ImageEncoder", "TEncoder", "build_encoder", "encoder_parameters", "register_encoder"]


class ImageEncoder(nn.Module):
    """Base class: checks and scales uint8 images, flattens leading dimensions.

    Subclasses build ``self.net`` (a module mapping ``[N, C, H, W]`` float images in
    ``[0, 1]`` to ``[N, embed_dim]``) and list their constructor arguments in
    :meth:`config`, which checkpoints record.

    Args:
        in_channels: channels ``C`` of the input frames.
        image_size: height and width of the (square) input frames.
        embed_dim: size of the embeddings.

    Examples:
        A subclass builds ``self.net``; here each channel's mean brightness, which shows the
        scaling: a frame of 255s comes out as 1.

        >>> import torch
        >>> from vep_torchrl.models import ImageEncoder
        >>> class MeanBrightness(ImageEncoder):
        ...     def __init__(self, in_channels=1, image_size=8):
        ...         super().__init__(in_channels, image_size, embed_dim=in_channels)
        ...         self.net = torch.nn.Sequential(torch.nn.AdaptiveAvgPool2d(1), torch.nn.Flatten())
        >>> enc = MeanBrightness(in_channels=2)
        >>> enc(torch.full((5, 3, 2, 8, 8), 255, dtype=torch.uint8)).shape  # leading dimensions are kept
        torch.Size([5, 3, 2])
        >>> enc(torch.full((1, 2, 8, 8), 255, dtype=torch.uint8))
        tensor([[1., 1.]])
        >>> enc.input_shape, enc.config()
        ((2, 8, 8), {'in_channels': 2, 'image_size': 8, 'embed_dim': 2})
        >>> enc(torch.zeros(1, 2, 8, 8))
        Traceback (most recent call last):
        ...
        TypeError: MeanBrightness takes uint8 images (it scales them itself), got torch.float32; ...
    """

    net: nn.Module

    def __init__(self, in_channels: int, image_size: int, embed_dim: int):
        super().__init__()
        if in_channels < 1 or image_size < 1 or embed_dim < 1:
            raise ValueError(
                f"in_channels, image_size and embed_dim must be positive, got {in_channels}, {image_size}, {embed_dim}."
            )
        self.in_channels = int(in_channels)
        self.image_size = int(image_size)
        self.embed_dim = int(embed_dim)

    @property
    def input_shape(self) -> tuple[int, int, int]:
        return (self.in_channels, self.image_size, self.image_size)

    def config(self) -> dict[str, Any]:
        return {"in_channels": self.in_channels, "image_size": self.image_size, "embed_dim": self.embed_dim}

    def _flat_size(self, features: nn.Module) -> int:
        try:
            with torch.no_grad():
                return int(features(torch.zeros(1, *self.input_shape)).numel())
        except RuntimeError as err:
            raise ValueError(
                f"{type(self).__name__}'s layers do not fit {self.image_size}x{self.image_size} frames ({err}); "
                "use larger frames or another encoder."
            ) from err

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        if pixels.dtype != torch.uint8:
            raise TypeError(
                f"{type(self).__name__} takes uint8 images (it scales them itself), got {pixels.dtype}; "
                "pass the frames as stored, not divided by 255."
            )
        if pixels.dim() < 3 or tuple(pixels.shape[-3:]) != self.input_shape:
            raise ValueError(
                f"{type(self).__name__} expects images of shape [..., {self.in_channels}, {self.image_size}, "
                f"{self.image_size}] (C, H, W), got {tuple(pixels.shape)}. Build it with "
                "in_channels/image_size matching the dataset's frame_shape."
            )
        lead = pixels.shape[:-3]
        x = pixels.reshape(-1, *self.input_shape).float().div_(255.0)
        return self.net(x).reshape(*lead, self.embed_dim)


class ConvEncoder(ImageEncoder):
    """The Nature-CNN (Mnih et al. 2015) widths for 84x84 frames (Atari, navigation).

    Conv 8x8/4 (32), conv 4x4/2 (64), conv 3x3/1 (64), each with ReLU, then a linear layer
    to ``embed_dim`` (64 by default, docs/design.md, Models and checkpoints). Any channel count.

    Args:
        in_channels: channels of the input frames (1 for grey frames).
        image_size: height and width of the square input frames (36 or more).
        embed_dim: size of the embeddings.

    Examples:
        >>> import torch
        >>> from vep_torchrl import ConvEncoder
        >>> enc = ConvEncoder(in_channels=1, image_size=84, embed_dim=64)
        >>> enc(torch.zeros(2, 3, 1, 84, 84, dtype=torch.uint8)).shape
        torch.Size([2, 3, 64])
        >>> enc.net[1].in_features == 64 * 7 * 7  # the last conv's 7x7 map of 84x84 frames
        True
    """

    def __init__(self, in_channels: int = 1, image_size: int = 84, embed_dim: int = 64):
        super().__init__(in_channels, image_size, embed_dim)
        features = nn.Sequential(
            nn.Conv2d(in_channels, 32, 8, stride=4),
            nn.ReLU(),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        self.net = nn.Sequential(features, nn.Linear(self._flat_size(features), embed_dim))


class DMCVBEncoder(ImageEncoder):
    """A conv encoder for 64x64 multi-camera frames (the ant maze: 3 cameras x RGB = 9 channels).

    Four 4x4 stride-2 convolutions (32, 64, 128, 256 channels) with ReLU, then a linear
    layer to ``embed_dim`` (the paper's ant-maze policy takes a 64-d embedding).

    Args:
        in_channels: channels of the input frames (9: three RGB cameras).
        image_size: height and width of the square input frames (46 or more).
        embed_dim: size of the embeddings.

    Examples:
        >>> import torch
        >>> from vep_torchrl import DMCVBEncoder
        >>> enc = DMCVBEncoder(in_channels=9, image_size=64, embed_dim=64)
        >>> enc(torch.zeros(2, 9, 64, 64, dtype=torch.uint8)).shape
        torch.Size([2, 64])
        >>> enc.net[1].in_features == 256 * 2 * 2  # the last conv's 2x2 map of 64x64 frames
        True
    """

    def __init__(self, in_channels: int = 9, image_size: int = 64, embed_dim: int = 64):
        super().__init__(in_channels, image_size, embed_dim)
        layers: list[nn.Module] = []
        width = in_channels
        for out in (32, 64, 128, 256):
            layers += [nn.Conv2d(width, out, 4, stride=2), nn.ReLU()]
            width = out
        features = nn.Sequential(*layers, nn.Flatten())
        self.net = nn.Sequential(features, nn.Linear(self._flat_size(features), embed_dim))


class TEncoder(ImageEncoder):
    """The VEP authors' 512-d encoder layout (``prtr4gym:models/atari_vae.py``, ``TEncoder``).

    ZeroPad(2,2,2,2), conv 8x8/4 (32), ReLU, ZeroPad(1,2,1,2), conv 4x4/2 (64), ReLU,
    conv 11x11 (1024), ReLU, conv 1x1 (``embed_dim``, 512 there), flattened. For 84x84
    frames the last feature map is 1x1.

    Args:
        in_channels: channels of the input frames.
        image_size: must be 84 (the layout ends in a 1x1 map for 84x84 frames only).
        embed_dim: size of the embeddings (512 in the authors' code).

    Examples:
        >>> import torch
        >>> from vep_torchrl import TEncoder
        >>> enc = TEncoder(in_channels=1, embed_dim=512)
        >>> enc(torch.zeros(2, 1, 84, 84, dtype=torch.uint8)).shape
        torch.Size([2, 512])
        >>> TEncoder(image_size=64)
        Traceback (most recent call last):
        ...
        ValueError: TEncoder's layout ends in a 1x1 map for 84x84 frames only, got image_size=64. ...
    """

    def __init__(self, in_channels: int = 1, image_size: int = 84, embed_dim: int = 512):
        super().__init__(in_channels, image_size, embed_dim)
        features = nn.Sequential(
            nn.ZeroPad2d((2, 2, 2, 2)),
            nn.Conv2d(in_channels, 32, 8, stride=4),
            nn.ReLU(),
            nn.ZeroPad2d((1, 2, 1, 2)),
            nn.Conv2d(32, 64, 4, stride=2),
            nn.ReLU(),
            nn.Conv2d(64, 1024, 11),
            nn.ReLU(),
            nn.Conv2d(1024, embed_dim, 1),
            nn.Flatten(),
        )
        if image_size != 84:
            raise ValueError(
                f"TEncoder's layout ends in a 1x1 map for 84x84 frames only, got image_size={image_size}. "
                "Use image_size=84 or ConvEncoder."
            )
        self.net = features


#: encoder classes by name, for checkpoints (loading never unpickles code)
ENCODERS: dict[str, type[ImageEncoder]] = {}


def register_encoder(cls: type[ImageEncoder]) -> type[ImageEncoder]:
    """Make an :class:`ImageEncoder` subclass loadable from checkpoints (usable as a decorator).

    The class is recorded in :data:`ENCODERS` under its ``__name__``; registering a name
    again replaces the earlier class.

    Args:
        cls: the :class:`ImageEncoder` subclass.

    Returns:
        ``cls`` itself.

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from vep_torchrl.models import ENCODERS, ImageEncoder, build_encoder, register_encoder
        >>> from vep_torchrl.models import load_encoder, save_encoder
        >>> @register_encoder
        ... class DocLinearEncoder(ImageEncoder):
        ...     def __init__(self, in_channels=1, image_size=8, embed_dim=4):
        ...         super().__init__(in_channels, image_size, embed_dim)
        ...         linear = torch.nn.Linear(in_channels * image_size**2, embed_dim)
        ...         self.net = torch.nn.Sequential(torch.nn.Flatten(), linear)
        >>> ENCODERS["DocLinearEncoder"] is DocLinearEncoder
        True
        >>> enc = build_encoder({"class": "DocLinearEncoder", "embed_dim": 3}, (1, 8, 8))  # as configs do
        >>> path = save_encoder(enc, tempfile.mkdtemp() + "/encoder")
        >>> g = torch.Generator().manual_seed(0)
        >>> frames = torch.randint(0, 256, (2, 1, 8, 8), dtype=torch.uint8, generator=g)
        >>> torch.equal(load_encoder(path)(frames), enc(frames))
        True
        >>> del ENCODERS["DocLinearEncoder"]  # unregister (the example leaves the registry as it was)
    """
    if not (isinstance(cls, type) and issubclass(cls, ImageEncoder)):
        raise TypeError(f"register_encoder takes an ImageEncoder subclass, got {cls!r}.")
    ENCODERS[cls.__name__] = cls
    return cls


for _cls in (ConvEncoder, DMCVBEncoder, TEncoder):
    register_encoder(_cls)


def encoder_parameters(spec: dict[str, Any], frame_shape: Sequence[int], *, source: str = "the data") -> int:
    """How many parameters :func:`build_encoder` would give this encoder, counted on
    torch's ``meta`` device: nothing is allocated, so an absurd ``embed_dim`` costs nothing
    to measure."""
    with torch.device("meta"):
        return sum(p.numel() for p in build_encoder(spec, frame_shape, source=source).parameters())


def build_encoder(spec: dict[str, Any], frame_shape: Sequence[int], *, source: str = "the data") -> ImageEncoder:
    """A fresh encoder from ``{"class": name, **arguments}`` for frames of ``frame_shape``
    (``[C, H, W]``, square); ``in_channels`` and ``image_size`` default to the frames'.

    Args:
        spec: the registered class name under ``"class"`` (default ``"ConvEncoder"``) and
            its keyword arguments.
        frame_shape: ``[C, H, W]`` of the frames the encoder will take.
        source: what the frames come from, for error messages.

    Returns:
        the :class:`ImageEncoder`, freshly initialised.

    Examples:
        >>> from vep_torchrl import build_encoder
        >>> enc = build_encoder({"class": "ConvEncoder", "embed_dim": 32}, (3, 64, 64))
        >>> type(enc).__name__, enc.config()
        ('ConvEncoder', {'in_channels': 3, 'image_size': 64, 'embed_dim': 32})
        >>> build_encoder({"class": "ConvEncoder", "in_channels": 1}, (3, 64, 64))
        Traceback (most recent call last):
        ...
        ValueError: encoder ConvEncoder is configured for 1x64x64 frames but the data has (3, 64, 64): ...
    """
    spec = dict(spec)
    name = spec.pop("class", "ConvEncoder")
    if name not in ENCODERS:
        raise ValueError(f"unknown encoder class {name!r}; known: {sorted(ENCODERS)}.")
    shape = tuple(int(s) for s in frame_shape)
    if len(shape) != 3 or shape[1] != shape[2]:
        raise ValueError(f"encoders take square [C, H, W] frames; {source} has frames of shape {shape}.")
    spec.setdefault("in_channels", shape[0])
    spec.setdefault("image_size", shape[1])
    if (spec["in_channels"], spec["image_size"]) != (shape[0], shape[1]):
        raise ValueError(
            f"encoder {name} is configured for {spec['in_channels']}x{spec['image_size']}x{spec['image_size']} "
            f"frames but {source} has {shape}: drop in_channels/image_size from the encoder config."
        )
    return ENCODERS[name](**spec)
