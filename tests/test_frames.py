"""GrayFrames and ResizeFrames: a user's own gymnasium Atari env composed with TorchRL
transforms and the frozen encoder, and the values checked against computations by hand."""

import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, LazyTensorStorage, TensorDictReplayBuffer, Unbounded
from torchrl.envs import CatFrames, Compose, GymEnv, SerialEnv, ToTensorImage, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.models import build_encoder
from vep_torchrl.transforms import FrozenEncoder, GrayFrames, ResizeFrames

DIM = 16


def pong():
    import ale_py

    gym.register_envs(ale_py)
    return GymEnv("ALE/Pong-v5", from_pixels=True)


def pipeline(encoder):
    """docs/composing.md's pipeline."""
    return Compose(
        ToTensorImage(from_int=False, dtype=torch.uint8),  # [210, 160, 3] -> [3, 210, 160], uint8
        GrayFrames(),
        ResizeFrames(84, 84),
        FrozenEncoder(encoder),
        CatFrames(N=4, dim=-1, in_keys=["embedding"], out_keys=["embedding_stack"]),
    )


def encoder():
    torch.manual_seed(0)
    return build_encoder({"class": "ConvEncoder", "embed_dim": DIM}, (1, 84, 84))


def test_a_gymnasium_atari_env_composes_with_the_frozen_encoder():
    env = TransformedEnv(pong(), pipeline(encoder()))
    try:
        check_env_specs(env)
        spec = env.observation_spec
        assert "pixels" not in spec.keys() and spec["embedding"].shape == (DIM,)
        assert spec["embedding_stack"].shape == (4 * DIM,)
        td = env.rollout(5)
        assert td["embedding_stack"].shape == (5, 4 * DIM) and td["next", "embedding_stack"].shape == (5, 4 * DIM)
    finally:
        env.close()


def test_frames_before_the_encoder_are_gray_84x84_uint8():
    transforms = Compose(ToTensorImage(from_int=False, dtype=torch.uint8), GrayFrames(), ResizeFrames(84, 84))
    env = TransformedEnv(pong(), transforms)
    try:
        check_env_specs(env)
        spec = env.observation_spec["pixels"]
        assert spec.shape == (1, 84, 84) and spec.dtype == torch.uint8
        td = env.rollout(3)
        assert td["pixels"].shape == (3, 1, 84, 84) and td["pixels"].dtype == torch.uint8
    finally:
        env.close()


def test_batched_env_with_channels_last_frames():
    # no ToTensorImage: the frames stay [H, W, C]; the transforms run outside a SerialEnv
    env = TransformedEnv(SerialEnv(2, pong), Compose(GrayFrames(), ResizeFrames(84, 84)))
    try:
        check_env_specs(env)
        assert env.observation_spec["pixels"].shape == (2, 84, 84, 1)
        td = env.rollout(3)
        assert td["pixels"].shape == (2, 3, 84, 84, 1) and td["pixels"].dtype == torch.uint8
    finally:
        env.close()


def test_gray_is_the_bt601_weighted_sum():
    rgb = torch.tensor([[[255, 0], [10, 200]], [[0, 255], [20, 100]], [[0, 0], [30, 50]]], dtype=torch.uint8)  # [3, 2, 2]
    r, g, b = rgb.double()
    by_hand = 0.299 * r + 0.587 * g + 0.114 * b  # 76.245, 149.685, 18.3, 124.4 -> rounded
    gray = GrayFrames()._apply_transform(rgb)
    assert gray.dtype == torch.uint8 and gray.shape == (1, 2, 2)
    assert torch.equal(gray[0], by_hand.round().to(torch.uint8))
    assert gray[0].tolist() == [[76, 150], [18, 124]]
    # floats stay floats, unrounded; channels-last gives the same numbers
    as_float = GrayFrames()._apply_transform(rgb.double() / 255)
    assert as_float.dtype == torch.float64 and torch.allclose(as_float[0], by_hand / 255)
    hwc = GrayFrames()._apply_transform(rgb.permute(1, 2, 0))
    assert hwc.shape == (2, 2, 1) and torch.equal(hwc[..., 0], gray[0])


def test_gray_matches_ale_own_grayscale_frames():
    import ale_py

    gym.register_envs(ale_py)
    frames = {}
    for obs_type in ("rgb", "grayscale"):
        env = gym.make("ALE/Pong-v5", obs_type=obs_type, frameskip=1, repeat_action_probability=0.0)
        obs, _ = env.reset(seed=0)
        for action in (1, 2, 3, 2, 2):
            obs, *_ = env.step(action)
        frames[obs_type] = torch.from_numpy(obs)
        env.close()
    gray = GrayFrames()._apply_transform(frames["rgb"])  # [210, 160, 1]
    assert torch.equal(gray[..., 0], frames["grayscale"])


def test_resize_of_a_constant_image_is_constant():
    for mode in ("bilinear", "area", "nearest", "nearest-exact"):
        for value, dtype in ((173, torch.uint8), (0.25, torch.float32)):
            frames = torch.full((2, 3, 1, 210, 160), value, dtype=dtype)
            out = ResizeFrames(84, 84, mode=mode)._apply_transform(frames)
            assert out.shape == (2, 3, 1, 84, 84) and out.dtype == dtype
            assert torch.allclose(out.double(), torch.full(out.shape, value, dtype=torch.float64), rtol=0, atol=1e-6), mode
            assert dtype != torch.uint8 or torch.all(out == value)  # integers exactly
    up = ResizeFrames(height=40, width=50)._apply_transform(torch.full((3, 20, 10), 9, dtype=torch.uint8))
    assert up.shape == (3, 40, 50) and torch.all(up == 9)


def test_area_resize_averages_blocks_and_layouts_agree():
    torch.manual_seed(0)
    frames = torch.randint(0, 256, (4, 3, 8, 6), dtype=torch.uint8)
    blocks = frames.double().reshape(4, 3, 4, 2, 3, 2).mean((3, 5))  # 2x2 block means
    out = ResizeFrames(height=4, width=3, mode="area")._apply_transform(frames)
    assert out.shape == (4, 3, 4, 3) and out.dtype == torch.uint8
    assert torch.equal(out, blocks.round().to(torch.uint8))
    # channels-last frames and extra leading dimensions give the same pixels
    hwc = ResizeFrames(height=4, width=3, mode="area", channels_last=True)._apply_transform(frames.permute(0, 2, 3, 1).contiguous())
    assert torch.equal(hwc.permute(0, 3, 1, 2), out)
    stacked = ResizeFrames(height=4, width=3, mode="area")._apply_transform(frames.reshape(2, 2, 3, 8, 6))
    assert torch.equal(stacked.reshape(4, 3, 4, 3), out)
    assert ResizeFrames(height=8, width=6)._apply_transform(frames) is frames  # already the size


def test_default_resize_is_close_to_ale_preprocessing():
    """ale-py's vector env (the shooter suite's frames) gray-scales and resizes in C++; the
    default bilinear + antialias comes within a fraction of a level on average."""
    import ale_py
    from ale_py.vector_env import AtariVectorEnv

    gym.register_envs(ale_py)
    vec = AtariVectorEnv("pong", 1, img_height=84, img_width=84, grayscale=True, stack_num=1, frameskip=1,
                         noop_max=0, repeat_action_probability=0.0, use_fire_reset=False)
    single = gym.make("ALE/Pong-v5", obs_type="rgb", frameskip=1, repeat_action_probability=0.0)
    ours, theirs = [], []
    try:
        obs, _ = vec.reset(seed=0)
        rgb, _ = single.reset(seed=0)
        for action in [0] * 3 + [2, 3] * 10:
            ours.append(torch.from_numpy(rgb))
            theirs.append(torch.from_numpy(np.asarray(obs)).reshape(84, 84))
            obs, *_ = vec.step(np.array([action]))
            rgb, *_ = single.step(action)
    finally:
        vec.close()
        single.close()
    frames = Compose(GrayFrames(), ResizeFrames(84, 84))(TensorDict({"pixels": torch.stack(ours)}, [len(ours)]))["pixels"]
    diff = (frames[..., 0].double() - torch.stack(theirs).double()).abs()
    assert diff.mean() < 0.5


def test_specs_keep_kind_dtype_and_bounds():
    spec = Composite(pixels=Bounded(low=0, high=255, shape=(2, 3, 100, 120), dtype=torch.uint8))
    gray = GrayFrames().transform_observation_spec(spec.clone())["pixels"]
    assert isinstance(gray, Bounded) and gray.shape == (2, 1, 100, 120) and gray.dtype == torch.uint8
    assert torch.all(gray.space.low == 0) and torch.all(gray.space.high == 255)
    small = ResizeFrames(height=84, width=64).transform_observation_spec(Composite(pixels=gray))["pixels"]
    assert isinstance(small, Bounded) and small.shape == (2, 1, 84, 64) and small.dtype == torch.uint8
    assert torch.all(small.space.high == 255)
    # bounds that differ per channel map to the gray of the bounds
    low = torch.tensor([10.0, 20.0, 30.0]).view(3, 1, 1).expand(3, 4, 4).clone()
    tight = Composite(pixels=Bounded(low=low, high=low + 100, shape=(3, 4, 4), dtype=torch.float32))
    out = GrayFrames().transform_observation_spec(tight)["pixels"]
    assert torch.allclose(out.space.low, torch.full((1, 4, 4), 0.299 * 10 + 0.587 * 20 + 0.114 * 30))
    # unbounded stays unbounded; out_keys keep the input
    free = Composite(rgb=Unbounded(shape=(5, 5, 3), dtype=torch.float32))
    both = GrayFrames(["rgb"], ["gray"]).transform_observation_spec(free)
    assert isinstance(both["gray"], Unbounded) and both["gray"].shape == (5, 5, 1) and both["rgb"].shape == (5, 5, 3)


def test_replay_buffer_samples_are_transformed():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(10), batch_size=4)
    rb.append_transform(Compose(GrayFrames(), ResizeFrames(21, 21)))
    rb.extend(TensorDict({"pixels": torch.randint(0, 256, (10, 3, 42, 42), dtype=torch.uint8)}, [10]))
    batch = rb.sample()
    assert batch["pixels"].shape == (4, 1, 21, 21) and batch["pixels"].dtype == torch.uint8


def test_errors_say_what_is_wrong():
    with pytest.raises(ValueError, match="RGB frames"):
        GrayFrames()._apply_transform(torch.zeros(4, 10, 10))
    with pytest.raises(ValueError, match="mode must be one of"):
        ResizeFrames(84, mode="bicubic")
    with pytest.raises(ValueError, match="antialias"):
        ResizeFrames(84, mode="area", antialias=True)
    with pytest.raises(ValueError, match="positive integer"):
        ResizeFrames(0)


def test_resize_frames_takes_torchrls_resize_names_and_refuses_the_ambiguous_call():
    frames = torch.arange(2 * 3 * 8 * 6, dtype=torch.uint8).reshape(2, 3, 8, 6)
    named = ResizeFrames(height=4, width=3, mode="area")
    # TorchRL's Resize(w, h, interpolation=) names give the same transform
    for same in (ResizeFrames(w=3, h=4, interpolation="area"), ResizeFrames(width=3, height=4, mode="area")):
        assert torch.equal(same._apply_transform(frames), named._apply_transform(frames))
    assert (ResizeFrames(84).height, ResizeFrames(84).width) == (84, 84) == (ResizeFrames(w=84).height, ResizeFrames(h=84).width)
    assert (ResizeFrames(height=84).width, ResizeFrames(84, 84).width) == (84, 84)
    message = re.escape("ResizeFrames(4, 3) is ambiguous: TorchRL's Resize reads two sizes as (w, h), this transform read "
                        "them as (height, width). Name them: ResizeFrames(height=4, width=3) or ResizeFrames(w=3, h=4).")
    with pytest.raises(ValueError, match=message):
        ResizeFrames(4, 3)
    with pytest.raises(ValueError, match="not both"):
        ResizeFrames(84, w=84)
    with pytest.raises(ValueError, match="not both"):
        ResizeFrames(height=84, h=84)
    with pytest.raises(ValueError, match="mode or interpolation"):
        ResizeFrames(84, mode="area", interpolation="area")
    with pytest.raises(ValueError, match="needs a size"):
        ResizeFrames()
    with pytest.raises(KeyError, match="does not observe"):
        GrayFrames(["rgb"]).transform_observation_spec(Composite(pixels=Unbounded(shape=(3, 4, 4))))


def test_the_docs_pipeline_runs_as_written(tmp_path):
    """docs/composing.md's code block, with a freshly saved encoder for the checkpoint."""
    from pathlib import Path

    from vep_torchrl.models import save_encoder

    page = (Path(__file__).resolve().parent.parent / "docs" / "composing.md").read_text()
    code = page.split("```python\n", 1)[1].split("```", 1)[0]
    assert code.count("\n") <= 14  # about ten lines
    torch.manual_seed(0)
    path = save_encoder(build_encoder({"class": "ConvEncoder"}, (1, 84, 84)), tmp_path / "encoder")
    assert "runs/vep_si/encoder" in code and "env.rollout(100)" in code
    namespace = {}
    exec(code.replace("runs/vep_si/encoder", str(path)).replace("env.rollout(100)", "env.rollout(6)"), namespace)
    assert namespace["td"]["embedding_stack"].shape == (6, 256)
    namespace["env"].close()
