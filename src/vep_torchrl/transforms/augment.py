"""Random-shift augmentation of image batches (DrQ, Kostrikov et al. 2021; RAD, Laskin et al. 2020).

Pixel encoders trained on a few hundred thousand frames overfit the exact pixel positions
of sprites; shifting each image by a few pixels is the standard cheap lever for their
sample efficiency. :class:`RandomShift` replicate-pads each image by ``pad`` pixels and
crops it back to its size at a uniform random offset in ``[0, 2 * pad]`` per axis, one
offset per image. Everything but the last three dimensions is a batch of images, so the
anchor, positive and negative of a ``[B, 3]`` triplet batch each get their own shift,
while the frames of a stack (stacked on channels, ``[..., k * C, H, W]``) move as one image.

The shift is an integer gather (clamped row and column indices), so uint8 frames stay
uint8 and the result equals padding with ``mode="replicate"`` followed by a crop, exactly.
Offsets come from the transform's own ``torch.Generator``: the sampler's draws do not
depend on whether augmentation is on, and :meth:`state_dict` carries the generator so a
resumed run draws the same shifts as an uninterrupted one.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from ..config_checks import check_named_mapping, near_misses
from ..data.schema import PIXELS

__all__ = ["AUGMENTATIONS", "RandomShift", "make_augmentation"]

#: the augmentation specs `augment:` accepts in a pretraining config
AUGMENTATIONS = ("none", "shift")


def shift_images(images: torch.Tensor, pad: int, generator: torch.Generator | None = None) -> torch.Tensor:
    """``images`` ``[..., C, H, W]``, each replicate-padded by ``pad`` and cropped back at a
    random offset (one per image, drawn from ``generator``)."""
    if images.ndim < 3:
        raise ValueError(f"random shift needs images [..., C, H, W], got shape {tuple(images.shape)}.")
    *lead, c, h, w = images.shape
    flat = images.reshape(-1, c, h, w)
    n = flat.shape[0]
    offsets = torch.randint(0, 2 * pad + 1, (2, n), generator=generator, device=images.device) - pad
    rows = (torch.arange(h, device=images.device) + offsets[0, :, None]).clamp_(0, h - 1)  # [n, H]
    cols = (torch.arange(w, device=images.device) + offsets[1, :, None]).clamp_(0, w - 1)  # [n, W]
    picked = flat[torch.arange(n, device=images.device)[:, None, None], :, rows[:, :, None], cols[:, None, :]]  # [n, H, W, C]
    return picked.permute(0, 3, 1, 2).reshape(*lead, c, h, w)


class RandomShift(Transform):
    """Shift every image of ``in_keys`` by up to ``pad`` pixels (replicate padding), one
    random offset per image; a replay-buffer transform (``forward``) and an env transform
    (``_call``) alike.

    Args:
        pad: the largest shift in pixels, per axis (DrQ uses 4 on 84x84 frames).
        in_keys: the image entries (``"pixels"``).
        seed: seeds the transform's generator (``None``: torch's global generator).
    """

    def __init__(self, pad: int = 4, in_keys=(PIXELS,), *, seed: int | None = None):
        if (isinstance(pad, bool) or not isinstance(pad, numbers.Real) or not math.isfinite(pad) or int(pad) != pad
                or not 1 <= pad <= 1024):
            raise ValueError(f"RandomShift's pad (augment.pad) is a whole number of pixels from 1 to 1024, got {pad!r}.")
        super().__init__(in_keys=list(in_keys), out_keys=list(in_keys))
        self.pad = int(pad)
        self.generator = None if seed is None else torch.Generator().manual_seed(int(seed))

    def _apply_transform(self, images: torch.Tensor) -> torch.Tensor:
        h, w = images.shape[-2:]
        if 2 * self.pad >= min(h, w):
            raise ValueError(f"RandomShift(pad={self.pad}) shifts by up to {self.pad} pixels, too far for {h}x{w} images: "
                             f"use a pad below {min(h, w) // 2}.")
        return shift_images(images, self.pad, self.generator)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def state_dict(self, *args, **kwargs) -> dict[str, Any]:
        state = super().state_dict(*args, **kwargs)
        if self.generator is not None:
            state["generator"] = self.generator.get_state()
        return state

    def load_state_dict(self, state_dict: dict[str, Any], strict: bool = True, assign: bool = False):
        state = dict(state_dict)
        generator = state.pop("generator", None)
        if (generator is None) != (self.generator is None):
            raise ValueError("RandomShift.load_state_dict: the state and this transform disagree on having a seeded generator.")
        if generator is not None:
            self.generator.set_state(generator)
        return super().load_state_dict(state, strict=strict, assign=assign)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(pad={self.pad}, in_keys={self.in_keys})"


def make_augmentation(spec: dict[str, Any], *, seed: int) -> RandomShift | None:
    """The transform of an ``augment:`` spec: ``{kind: none}`` (None) or ``{kind: shift, pad: 4}``."""
    usage = "use {kind: none} or {kind: shift, pad: 4} (DrQ-style random shift by up to pad pixels)"
    check_named_mapping("augment", spec, usage + ".")
    spec = dict(spec)
    kind = spec.pop("kind", None)
    if kind == "none" and not spec:
        return None
    if kind == "shift" and set(spec) <= {"pad"}:
        return RandomShift(spec.get("pad", 4), seed=seed)
    hint = near_misses([kind], ("none", "shift")) if kind not in ("none", "shift") else near_misses(set(spec) - {"pad"}, ("pad",))
    raise ValueError(f"bad augment spec {dict(kind=kind, **spec)!r}: {usage}.{hint}")
