"""Random-shift augmentation: exact against padding and cropping, per image, seeded, resumable."""

import re

import pytest
import torch
from tensordict import TensorDict

from vep_torchrl.transforms.augment import RandomShift, make_augmentation, shift_images


def _padded_crop(image: torch.Tensor, pad: int, dy: int, dx: int) -> torch.Tensor:
    """The definition: replicate-pad by ``pad``, crop back at offset (pad + dy, pad + dx)."""
    h, w = image.shape[-2:]
    padded = torch.nn.functional.pad(image[None].float(), (pad, pad, pad, pad), mode="replicate")[0]
    return padded[:, pad + dy : pad + dy + h, pad + dx : pad + dx + w].to(image.dtype)


def test_shift_equals_replicate_padding_and_a_crop_image_by_image():
    g = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (5, 3, 2, 12, 10), dtype=torch.uint8, generator=g)
    out = shift_images(images, 3, torch.Generator().manual_seed(7))
    assert out.dtype == torch.uint8 and out.shape == images.shape
    offsets = torch.randint(0, 7, (2, 15), generator=torch.Generator().manual_seed(7)) - 3  # the same draws
    flat_in, flat_out = images.reshape(15, 2, 12, 10), out.reshape(15, 2, 12, 10)
    for i in range(15):
        assert torch.equal(flat_out[i], _padded_crop(flat_in[i], 3, int(offsets[0, i]), int(offsets[1, i])))
    # one offset per image: the channels of an image (a frame stack) move together, images differ
    assert len({(int(a), int(b)) for a, b in offsets.T}) > 1


def test_the_transform_shifts_each_triplet_member_and_is_seeded_and_resumable():
    g = torch.Generator().manual_seed(1)
    batch = TensorDict({"pixels": torch.randint(0, 256, (64, 3, 1, 16, 16), dtype=torch.uint8, generator=g),
                        "mc_value": torch.rand(64, 3, generator=g)}, batch_size=[64, 3])
    a, b = RandomShift(2, seed=3), RandomShift(2, seed=3)
    first = a(batch.clone())
    assert torch.equal(first["mc_value"], batch["mc_value"])  # only the images move
    assert not torch.equal(first["pixels"], batch["pixels"])
    assert torch.equal(first["pixels"], b(batch.clone())["pixels"])
    state = a.state_dict()
    second = a(batch.clone())["pixels"]
    c = RandomShift(2, seed=99)
    c.load_state_dict(state)  # a resumed run draws the shifts the uninterrupted one drew
    assert torch.equal(c(batch.clone())["pixels"], second)
    # the three members of a triplet are shifted independently: some differ from their neighbour's shift
    moved = first["pixels"] != batch["pixels"]  # [64, 3, 1, 16, 16]: where each member's image changed
    assert not all(torch.equal(moved[i, 0], moved[i, 1]) for i in range(64))


def test_bad_specs_and_sizes_are_refused_with_the_fix():
    with pytest.raises(ValueError, match=re.escape("pad (augment.pad) is a whole number of pixels from 1 to 1024, got 0.")):
        RandomShift(0)
    with pytest.raises(ValueError, match=r"too far for 6x6 images: use a pad below 3"):
        RandomShift(4)(TensorDict({"pixels": torch.zeros(2, 1, 6, 6, dtype=torch.uint8)}, batch_size=[2]))
    with pytest.raises(ValueError, match=r"bad augment spec .*use \{kind: none\} or \{kind: shift, pad: 4\}"):
        make_augmentation({"kind": "crop"}, seed=0)
    assert make_augmentation({"kind": "none"}, seed=0) is None
    assert make_augmentation({"kind": "shift"}, seed=0).pad == 4
