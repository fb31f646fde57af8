"""FrozenEncoder, tested the way TorchRL tests its transforms: single, serial and parallel envs,
Compose, replay buffers and check_env_specs."""

import functools
import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import CatFrames, Compose, ParallelEnv, SerialEnv, TransformedEnv
from torchrl.envs.utils import check_env_specs

from vep_torchrl.envs import ToyClimbEnv
from vep_torchrl.models import ConvEncoder, save_encoder
from vep_torchrl.transforms import FrozenEncoder, encoder_transforms

SIZE, DIM = 36, 8


def encoder():
    torch.manual_seed(0)
    return ConvEncoder(1, SIZE, DIM)


def toy_env(task=0):
    return ToyClimbEnv(task, size=SIZE)


def toy_env_with_encoder(task=0):
    return TransformedEnv(ToyClimbEnv(task, size=SIZE), FrozenEncoder(encoder(), del_keys=False))


def expected_embedding(pixels):
    with torch.no_grad():
        return encoder()(pixels)


def test_single_env_embeds_every_reset_and_step():
    env = TransformedEnv(toy_env(), FrozenEncoder(encoder(), del_keys=False))
    check_env_specs(env)
    td = env.rollout(12)
    assert td["embedding"].shape == (12, DIM) and td["next", "embedding"].shape == (12, DIM)
    assert torch.allclose(td["embedding"], expected_embedding(td["pixels"]), atol=1e-6)
    assert torch.allclose(td["next", "embedding"], expected_embedding(td["next", "pixels"]), atol=1e-6)
    reset = env.reset()
    assert torch.allclose(reset["embedding"], expected_embedding(reset["pixels"]), atol=1e-6)
    assert not td["embedding"].requires_grad
    spec = env.observation_spec["embedding"]
    assert spec.shape == (DIM,) and spec.dtype == torch.float32


def test_the_encoder_stays_frozen_in_training_mode():
    transform = FrozenEncoder(encoder())
    env = TransformedEnv(toy_env(), transform)
    env.train()
    transform.train()
    assert not transform.encoder.training
    assert all(not p.requires_grad for p in transform.encoder.parameters())


@pytest.mark.parametrize("where", ["outside", "inside"])
def test_serial_env(where):
    if where == "outside":
        env = TransformedEnv(SerialEnv(2, toy_env), FrozenEncoder(encoder(), del_keys=False))
    else:
        env = SerialEnv(2, toy_env_with_encoder)
    check_env_specs(env)
    td = env.rollout(6)
    assert td["embedding"].shape == (2, 6, DIM)
    assert torch.allclose(td["embedding"], expected_embedding(td["pixels"]), atol=1e-6)
    env.close()


@pytest.mark.parametrize("where", ["outside", "inside"])
def test_parallel_env(where):
    make = functools.partial(ToyClimbEnv, 1, size=SIZE)
    if where == "outside":
        env = TransformedEnv(ParallelEnv(2, make, mp_start_method="spawn"), FrozenEncoder(encoder(), del_keys=False))
    else:
        env = ParallelEnv(2, toy_env_with_encoder, mp_start_method="spawn")
    try:
        check_env_specs(env)
        td = env.rollout(5)
        assert td["embedding"].shape == (2, 5, DIM)
        assert torch.allclose(td["embedding"], expected_embedding(td["pixels"]), atol=1e-5)
    finally:
        env.close()


def test_compose_with_catframes_stacks_the_last_four_embeddings():
    env = TransformedEnv(toy_env(), encoder_transforms(encoder(), num_frames=4, del_keys=False))
    check_env_specs(env)
    td = env.rollout(7, break_when_any_done=False)
    stack = td["next", "embedding_stack"]
    assert stack.shape == (7, 4 * DIM)
    emb = torch.cat([td["embedding"][:1], td["next", "embedding"]])  # embeddings after reset, then each step
    for t in range(7):
        # frame t+1's stack holds embeddings t-2..t+1, the first repeated before the episode began
        idx = [max(0, t + 1 - k) for k in (3, 2, 1, 0)]
        assert torch.allclose(stack[t], torch.cat([emb[i] for i in idx]), atol=1e-6)


def test_del_keys_drops_pixels_from_data_and_spec():
    env = TransformedEnv(toy_env(), encoder_transforms(encoder()))
    check_env_specs(env)
    assert "pixels" not in env.observation_spec.keys()
    td = env.rollout(3)
    assert "pixels" not in td.keys() and "pixels" not in td["next"].keys()
    assert td["embedding_stack"].shape == (3, 4 * DIM)


@pytest.mark.parametrize("make", [lambda: FrozenEncoder(encoder()), lambda: encoder_transforms(encoder())],
                         ids=["FrozenEncoder", "encoder_transforms"])
def test_both_default_to_dropping_the_pixels(make):
    env = TransformedEnv(toy_env(), make())
    check_env_specs(env)
    assert "pixels" not in env.observation_spec.keys()
    td = env.rollout(3)
    assert "pixels" not in td.keys() and "pixels" not in td["next"].keys()


@pytest.mark.parametrize("del_keys", [True, False])
def test_an_embedding_written_over_its_image_is_kept(del_keys):
    env = TransformedEnv(toy_env(), FrozenEncoder(encoder(), out_keys=["pixels"], del_keys=del_keys))
    check_env_specs(env)
    assert env.observation_spec["pixels"].shape == (DIM,) and env.rollout(2)["pixels"].shape == (2, DIM)


def test_replay_buffer_samples_are_embedded():
    env = toy_env()
    data = env.rollout(20, break_when_any_done=False)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(50), batch_size=8)
    rb.append_transform(FrozenEncoder(encoder(), del_keys=True))
    rb.extend(data)
    batch = rb.sample()
    assert "pixels" not in batch.keys() and batch["embedding"].shape == (8, DIM)
    rows = batch["index"]
    assert torch.allclose(batch["embedding"], expected_embedding(data["pixels"][rows]), atol=1e-6)
    # the transform also runs on any batch shape
    frames = data["pixels"][:6].reshape(2, 3, 1, SIZE, SIZE)
    out = FrozenEncoder(encoder())(TensorDict({"pixels": frames}, [2, 3]))
    assert out["embedding"].shape == (2, 3, DIM)


def test_loads_a_checkpoint_path(tmp_path):
    path = save_encoder(encoder(), tmp_path / "enc")
    env = TransformedEnv(toy_env(), FrozenEncoder(path, del_keys=False))
    check_env_specs(env)
    td = env.rollout(4)
    assert torch.allclose(td["embedding"], expected_embedding(td["pixels"]), atol=1e-6)


def test_errors_say_what_is_wrong():
    with pytest.raises(ValueError, match=r"takes frames of shape \(1, 84, 84\) but the env's 'pixels' are \(1, 36, 36\)"):
        _ = TransformedEnv(toy_env(), FrozenEncoder(ConvEncoder(1, 84, DIM))).observation_spec
    with pytest.raises(KeyError, match="does not observe"):
        _ = TransformedEnv(toy_env(), FrozenEncoder(encoder(), in_keys=["rgb"])).observation_spec
    with pytest.raises(ValueError, match="pair up"):
        FrozenEncoder(encoder(), in_keys=["pixels"], out_keys=["a", "b"])
    with pytest.raises(TypeError, match=r"nn\.Module or a checkpoint path"):
        FrozenEncoder(42)


def test_a_plain_module_gets_its_embedding_width_from_the_spec():
    class Mean(torch.nn.Module):
        def forward(self, x):
            return x.float().mean((-1, -2))  # [..., C]

    env = TransformedEnv(toy_env(), Compose(FrozenEncoder(Mean()), CatFrames(N=2, dim=-1, in_keys=["embedding"], out_keys=["stack"])))
    check_env_specs(env)
    assert env.observation_spec["embedding"].shape == (1,) and env.rollout(3)["stack"].shape == (3, 2)


@pytest.mark.parametrize("shape, fix", [
    ((210, 160, 3), "put ToTensorImage(from_int=False, dtype=torch.uint8) (channels-last frames to [C, H, W]), GrayFrames() "
                    "(RGB to gray), ResizeFrames(84) before the encoder"),
    ((3, 84, 84), "put GrayFrames() (RGB to gray) before the encoder"),
    ((1, 64, 64), "put ResizeFrames(84) before the encoder"),
    ((2, 84, 84), "2 channels where the encoder takes 1, which no resizing fixes"),
])
def test_a_frame_mismatch_names_the_env_transforms_that_fix_it(shape, fix):
    from vep_torchrl.transforms.frozen_encoder import check_frame_shape

    with pytest.raises(ValueError, match=re.escape(f"the encoder takes frames of shape (1, 84, 84) but the env's 'pixels' are {shape}: {fix}")):
        check_frame_shape(ConvEncoder(1, 84, 16), shape)


def test_the_repr_names_the_checkpoint(tmp_path):
    path = save_encoder(ConvEncoder(1, 36, 8), tmp_path / "enc")
    assert f"checkpoint={str(path)!r}" in repr(FrozenEncoder(path))
    assert "checkpoint" not in repr(FrozenEncoder(ConvEncoder(1, 36, 8)))
