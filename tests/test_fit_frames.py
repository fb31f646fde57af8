"""FitFrames and encoder_transforms(preprocess=True): a raw gymnasium frame reaches the encoder
through the same steps a user would compose by hand, with the specs kept correct."""

import re

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import Compose, ToTensorImage, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs import ToyClimbEnv
from vep_torchrl.models import ConvEncoder, build_encoder, save_encoder
from vep_torchrl.transforms import FitFrames, FrozenEncoder, GrayFrames, ResizeFrames, encoder_transforms


def by_hand(frames: torch.Tensor, shape, channels_last: bool) -> torch.Tensor:
    """The composition docs/composing.md writes out: channels first, gray, resize."""
    if channels_last:
        frames = frames.movedim(-1, -3)
    if frames.shape[-3] == 3 and shape[0] == 1:
        frames = GrayFrames(channels_last=False)._apply_transform(frames)
    return ResizeFrames(height=shape[1], width=shape[2], channels_last=False)._apply_transform(frames)


def test_random_layouts_colours_and_sizes_match_the_hand_composition():
    rng = np.random.default_rng(0)
    for _ in range(60):
        c = int(rng.choice([1, 3]))
        shape = (c, int(rng.integers(8, 40)), int(rng.integers(8, 40)))
        n = 3 if c == 3 or rng.random() < 0.5 else 1  # 3 channels into a gray encoder: grayscaled
        h, w = int(rng.integers(8, 60)), int(rng.integers(8, 60))
        channels_last = bool(rng.random() < 0.5)
        lead = tuple(int(v) for v in rng.integers(1, 3, size=int(rng.integers(0, 3))))
        frames = torch.from_numpy(rng.integers(0, 256, size=(*lead, h, w, n) if channels_last else (*lead, n, h, w),
                                               dtype=np.uint8))
        out = FitFrames(shape, channels_last=channels_last)._apply_transform(frames)
        assert out.shape == (*lead, *shape) and out.dtype == torch.uint8
        assert torch.equal(out, by_hand(frames, shape, channels_last))


def test_the_layout_is_read_from_the_shape():
    fit = FitFrames((1, 84, 84))
    assert fit.steps((210, 160, 3)) == ["channels first", "GrayFrames", "ResizeFrames(84, 84)"]
    assert fit.steps((3, 210, 160)) == ["GrayFrames", "ResizeFrames(84, 84)"]
    assert fit.steps((5, 1, 84, 84)) == []
    assert FitFrames((3, 64, 64)).steps((64, 64, 3)) == ["channels first"]


def test_a_raw_gymnasium_atari_env_reaches_the_encoder(tmp_path):
    import ale_py
    import gymnasium as gym
    from torchrl.envs import GymEnv

    gym.register_envs(ale_py)
    torch.manual_seed(0)
    path = save_encoder(ConvEncoder(1, 84, 16), tmp_path / "enc")
    env = TransformedEnv(GymEnv("ALE/Pong-v5", from_pixels=True), encoder_transforms(path, preprocess=True))
    check_env_specs(env)
    assert env.observation_spec["embedding_stack"].shape == (64,) and "pixels" not in env.observation_spec.keys()
    # the same embeddings as the hand-written pipeline on the same raw frames
    raw = TransformedEnv(GymEnv("ALE/Pong-v5", from_pixels=True)).rollout(5)["pixels"]
    hand = Compose(ToTensorImage(from_int=False, dtype=torch.uint8), GrayFrames(), ResizeFrames(84), FrozenEncoder(path))
    fitted = Compose(FitFrames((1, 84, 84)), FrozenEncoder(path))
    assert torch.equal(fitted(TensorDict({"pixels": raw}, [5]))["embedding"], hand(TensorDict({"pixels": raw}, [5]))["embedding"])


def test_bounded_specs_keep_their_bounds_and_unbounded_stay_unbounded():
    spec = Composite(pixels=Bounded(0, 255, shape=(2, 30, 20, 3), dtype=torch.uint8))
    out = FitFrames((1, 12, 12)).transform_observation_spec(spec)["pixels"]
    assert isinstance(out, Bounded) and out.shape == (2, 1, 12, 12) and out.dtype == torch.uint8
    assert int(out.space.low.min()) == 0 and int(out.space.high.max()) == 255
    spec = Composite(pixels=Unbounded(shape=(3, 30, 20), dtype=torch.float32))
    out = FitFrames((1, 12, 12)).transform_observation_spec(spec)["pixels"]
    assert isinstance(out, Unbounded) and out.shape == (1, 12, 12) and out.dtype == torch.float32


def test_replay_buffer_samples_are_fitted_without_a_spec():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=4)
    rb.append_transform(FitFrames((1, 16, 16)))
    rb.extend(TensorDict({"pixels": torch.randint(0, 256, (8, 40, 30, 3), dtype=torch.uint8)}, [8]))
    assert rb.sample()["pixels"].shape == (4, 1, 16, 16)


def test_the_toy_env_at_another_size_trains_through_a_preprocessed_pipeline():
    torch.manual_seed(0)
    encoder = build_encoder({"class": "ConvEncoder", "embed_dim": 8}, (1, 36, 36))
    env = TransformedEnv(ToyClimbEnv(task=1, size=52), encoder_transforms(encoder, preprocess=True, num_frames=2))
    check_env_specs(env)
    assert env.rollout(4)["embedding_stack"].shape == (4, 16)


def test_refusals_say_what_is_wrong():
    with pytest.raises(ValueError, match=re.escape("these have 4 channels (shape (4, 84, 84)), which no grayscale or resize fits")):
        FitFrames((3, 84, 84)).steps((4, 84, 84))
    with pytest.raises(ValueError, match=re.escape("cannot tell the channels of frames of shape (84, 84, 84)")):
        FitFrames((1, 84, 84)).steps((84, 84, 84))
    with pytest.raises(ValueError, match=re.escape("takes the encoder's input shape (C, H, W), got (84, 84)")):
        FitFrames((84, 84))
    with pytest.raises(ValueError, match="records none: give an ImageEncoder"):
        encoder_transforms(torch.nn.Flatten(), preprocess=True)
