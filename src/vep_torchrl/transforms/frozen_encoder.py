"""A pretrained encoder, frozen, as a TorchRL transform (docs/design.md, The frozen encoder in env pipelines).

``TransformedEnv(env, Compose(FrozenEncoder(path), CatFrames(N=4, dim=-1, ...)))`` turns
pixels into ``"embedding"`` at every reset and step and stacks the last four into
``"embedding_stack"``, the policy's input (paper Sec. IV-C). The same transform applies to
replay-buffer samples (``rb.append_transform``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import CatFrames, Compose, Transform

from ..data.schema import PIXELS
from ..models.checkpoint import load_encoder
from .fit_frames import FitFrames

__all__ = ["FrozenEncoder", "check_frame_shape", "encoder_transforms"]


class FrozenEncoder(Transform):
    """Embed image observations with a frozen encoder.

    Args:
        encoder: a module mapping uint8 ``[..., C, H, W]`` frames to ``[..., D]``, or the
            path of a checkpoint written by ``save_encoder`` / ``vep pretrain``.
        in_keys: the image entries (``["pixels"]``).
        out_keys: where the embeddings go (``["embedding"]``).
        del_keys: drop the images once embedded (from the data and the observation spec),
            so rollouts and buffers carry embeddings only (default, as in
            :func:`encoder_transforms`); ``False`` keeps them beside the embeddings.
        device: where the encoder runs; embeddings come back on the observations' device.

    The encoder is put in eval mode with gradients off, and stays so when the env or the
    transform is switched to training mode. Works on any batch shape: a single env, the
    outer env of a ``SerialEnv`` / ``ParallelEnv``, and replay-buffer samples.

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from vep_torchrl import ConvEncoder, FrozenEncoder, ToyClimbEnv, save_encoder
        >>> _ = torch.manual_seed(0)
        >>> path = save_encoder(ConvEncoder(1, 36, embed_dim=8), tempfile.mkdtemp() + "/encoder")
        >>> env = TransformedEnv(ToyClimbEnv(task=0), FrozenEncoder(path))
        >>> td = env.rollout(3)
        >>> td["embedding"].shape, "pixels" in td.keys()  # embedded at every step, the pixels dropped
        (torch.Size([3, 8]), False)
        >>> env.transform.encoder.training, any(p.requires_grad for p in env.transform.encoder.parameters())
        (False, False)

        The frames must be the encoder's; a mismatch names the transforms that fix it:

        >>> TransformedEnv(ToyClimbEnv(task=0, size=48), FrozenEncoder(path)).observation_spec
        Traceback (most recent call last):
        ...
        ValueError: the encoder takes frames of shape (1, 36, 36) but the env's 'pixels' are (1, 48, 48): put ResizeFrames(36) ...
    """

    def __init__(
        self,
        encoder: nn.Module | str | os.PathLike,
        in_keys: Sequence[NestedKey] = (PIXELS,),
        out_keys: Sequence[NestedKey] = ("embedding",),
        *,
        del_keys: bool = True,
        device: torch.device | str | None = None,
    ):
        if len(in_keys) != len(out_keys):
            raise ValueError(f"in_keys {list(in_keys)} and out_keys {list(out_keys)} must pair up one to one.")
        #: the checkpoint folder the encoder was loaded from (None: given as a module)
        self.checkpoint = None
        if isinstance(encoder, (str, os.PathLike)):
            checkpoint, encoder = os.fspath(encoder), load_encoder(encoder)
        else:
            checkpoint = None
        if not isinstance(encoder, nn.Module):
            raise TypeError(f"encoder must be an nn.Module or a checkpoint path, got {type(encoder).__name__}.")
        super().__init__(in_keys=list(in_keys), out_keys=list(out_keys))
        self.checkpoint = checkpoint
        self.encoder = encoder.to(device) if device is not None else encoder
        self.encoder.eval().requires_grad_(False)
        self.del_keys = bool(del_keys)
        self._device = None if device is None else torch.device(device)

    def train(self, mode: bool = True) -> FrozenEncoder:
        super().train(mode)
        self.encoder.eval()  # frozen: never in training mode
        return self

    @property
    def embed_dim(self) -> int | None:
        return getattr(self.encoder, "embed_dim", None)

    def _apply_transform(self, pixels: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            target = self._device if self._device is not None else pixels.device
            return self.encoder(pixels.to(target)).to(pixels.device)

    @property
    def _dropped_keys(self) -> list[NestedKey]:
        """The images ``del_keys`` removes: the in_keys no embedding is written over."""
        if not self.del_keys:
            return []
        return [key for key in self.in_keys if key not in self.out_keys]

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        out = super()._call(next_tensordict)
        dropped = self._dropped_keys
        return out.exclude(*dropped) if dropped else out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = super().forward(tensordict)
        dropped = self._dropped_keys
        return out.exclude(*dropped) if dropped else out

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in observation_spec.keys(include_nested=True):
                raise KeyError(f"FrozenEncoder reads {in_key!r}, which the env does not observe; its observations: {list(observation_spec.keys(True, True))}.")
            spec = observation_spec[in_key]
            check_frame_shape(self.encoder, spec.shape, in_key)
            dim = self.embed_dim
            if dim is None:
                dim = int(self._apply_transform(spec.zero()).shape[-1])
            observation_spec[out_key] = Unbounded(shape=(*spec.shape[:-3], dim), dtype=torch.float32, device=spec.device)
            if in_key in self._dropped_keys:
                del observation_spec[in_key]
        return observation_spec

    def __repr__(self) -> str:
        source = f", checkpoint={str(self.checkpoint)!r}" if self.checkpoint is not None else ""
        return (
            f"{type(self).__name__}(encoder={type(self.encoder).__name__}{source}, in_keys={self.in_keys}, "
            f"out_keys={self.out_keys}, del_keys={self.del_keys})"
        )


def check_frame_shape(encoder: nn.Module, shape: Sequence[int], key: NestedKey = PIXELS) -> None:
    """Raise if ``encoder`` (with an ``input_shape``) cannot take frames of ``shape[-3:]``,
    naming the env transforms that would make them fit."""
    expected = getattr(encoder, "input_shape", None)
    if expected is None or tuple(shape[-3:]) == tuple(expected):
        return
    c, h, w = (int(v) for v in expected)
    frames = [int(v) for v in shape[-3:]]
    add = []
    if frames[-1] in (1, 3) and frames[-1] < min(frames[:2]) and frames[0] not in (1, 3):  # channels-last [H, W, C]
        add.append("ToTensorImage(from_int=False, dtype=torch.uint8) (channels-last frames to [C, H, W])")
        frames = [frames[2], frames[0], frames[1]]
    channels = frames[0] == c or (frames[0] == 3 and c == 1)
    if frames[0] == 3 and c == 1:
        add.append("GrayFrames() (RGB to gray)")
    if tuple(frames[1:]) != (h, w):
        add.append(f"ResizeFrames({h})" if h == w else f"ResizeFrames(height={h}, width={w})")
    head = f"the encoder takes frames of shape {tuple(expected)} but the env's {key!r} are {tuple(shape[-3:])}"
    if not channels:
        raise ValueError(f"{head}: {frames[0]} channels where the encoder takes {c}, which no resizing fixes; build the env "
                         "with the frames the encoder was pretrained on, or pretrain an encoder on these frames.")
    raise ValueError(f"{head}: put {', '.join(add)} before the encoder in the env's transforms (docs/composing.md; "
                     "encoder_transforms(path, preprocess=True) adds them), or pretrain an encoder on these frames.")


def encoder_transforms(
    encoder: nn.Module | str | os.PathLike,
    *,
    num_frames: int = 4,
    in_key: NestedKey = PIXELS,
    out_key: NestedKey = "embedding_stack",
    del_keys: bool = True,
    preprocess: bool = False,
    device: torch.device | str | None = None,
) -> Compose:
    """The paper's policy input as one transform: the frozen encoder's embeddings of the last
    ``num_frames`` frames, concatenated (Sec. IV-C: four).

    Args:
        encoder: a checkpoint folder (``vep pretrain`` / ``save_encoder``) or an encoder module.
        num_frames: embeddings stacked by ``CatFrames(N=num_frames, dim=-1)``.
        in_key: the env's image entry.
        out_key: the stacked embeddings (``[..., num_frames * embed_dim]``).
        del_keys: drop the images once embedded (:class:`FrozenEncoder`).
        preprocess: put :class:`~vep_torchrl.transforms.FitFrames` first, built from the
            ``input_shape`` the encoder records, so the env's frames may come in any layout,
            colour and size (a gymnasium env's ``[210, 160, 3]``); off, they must already be
            the encoder's ``[C, H, W]``.
        device: where the encoder runs.

    Returns:
        ``Compose([FitFrames,] FrozenEncoder, CatFrames)``, to append to a ``TransformedEnv``.

    Examples:
        >>> import torch
        >>> from torchrl.envs import TransformedEnv
        >>> from torchrl.envs.utils import check_env_specs
        >>> from vep_torchrl import ToyClimbEnv, build_encoder, encoder_transforms
        >>> _ = torch.manual_seed(0)
        >>> encoder = build_encoder({"class": "ConvEncoder", "embed_dim": 8}, (1, 84, 84))
        >>> env = TransformedEnv(ToyClimbEnv(task=0, size=64), encoder_transforms(encoder, preprocess=True))
        >>> env.transform[0]
        FitFrames(shape=(1, 84, 84), in_keys=['pixels'], out_keys=['pixels'], channels_last=None, mode='bilinear')
        >>> check_env_specs(env)
        >>> env.rollout(3)["embedding_stack"].shape
        torch.Size([3, 32])
    """
    frozen = FrozenEncoder(encoder, [in_key], ["embedding"], del_keys=del_keys, device=device)
    steps = [frozen, CatFrames(N=num_frames, dim=-1, in_keys=["embedding"], out_keys=[out_key])]
    if preprocess:
        shape = getattr(frozen.encoder, "input_shape", None)
        if shape is None:
            raise ValueError(f"preprocess=True builds the frames' preprocessing from the encoder's input_shape, and this "
                             f"{type(frozen.encoder).__name__} records none: give an ImageEncoder (build_encoder, "
                             f"load_encoder) or compose GrayFrames / ResizeFrames yourself (docs/composing.md).")
        steps.insert(0, FitFrames(shape, [in_key]))
    return Compose(*steps)
