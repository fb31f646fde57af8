"""Encoders (shapes, scaling, errors) and their safetensors checkpoints."""

import json

import pytest
import torch

from vep_torchrl.models import (
    ENCODERS,
    ConvEncoder,
    DMCVBEncoder,
    ImageEncoder,
    TEncoder,
    load_encoder,
    register_encoder,
    save_encoder,
)


@pytest.mark.parametrize("cls,shape,dim", [
    (ConvEncoder, (1, 84, 84), 64), (ConvEncoder, (4, 84, 84), 32), (DMCVBEncoder, (9, 64, 64), 64),
    (TEncoder, (1, 84, 84), 512),
])
def test_any_leading_batch_shape_and_embedding_width(cls, shape, dim):
    enc = cls(in_channels=shape[0], image_size=shape[1], embed_dim=dim)
    x = torch.randint(0, 256, (2, 3, *shape), dtype=torch.uint8)
    out = enc(x)
    assert out.shape == (2, 3, dim)
    assert torch.allclose(out[1, 2], enc(x[1, 2]), atol=1e-6)  # rows are encoded independently


def test_scaling_happens_inside_forward():
    enc = ConvEncoder(1, 36, 8)
    x = torch.randint(0, 256, (5, 1, 36, 36), dtype=torch.uint8)
    assert torch.allclose(enc(x), enc.net(x.float() / 255.0), atol=1e-6)
    with pytest.raises(TypeError, match="takes uint8 images"):
        enc(x.float() / 255.0)


def test_shape_errors_say_what_to_change():
    enc = ConvEncoder(1, 84, 8)
    with pytest.raises(ValueError, match=r"expects images of shape \[\.\.\., 1, 84, 84\].*got \(2, 3, 84, 84\)"):
        enc(torch.zeros(2, 3, 84, 84, dtype=torch.uint8))
    with pytest.raises(ValueError, match="image_size=64"):
        TEncoder(1, 64)
    with pytest.raises(ValueError, match="must be positive"):
        ConvEncoder(0)


def test_checkpoint_round_trip_is_exact_and_records_provenance(tmp_path):
    torch.manual_seed(0)
    enc = DMCVBEncoder(in_channels=9, image_size=64, embed_dim=16)
    path = save_encoder(enc, tmp_path / "ck", method="vep", training={"seed": 3})
    config = json.loads((path / "config.json").read_text())
    assert config["class"] == "DMCVBEncoder" and config["kwargs"] == {"in_channels": 9, "image_size": 64, "embed_dim": 16}
    assert config["input_shape"] == [9, 64, 64] and config["method"] == "vep" and "torch" in config["versions"]
    back = load_encoder(path, expected_class=DMCVBEncoder)
    x = torch.randint(0, 256, (3, 9, 64, 64), dtype=torch.uint8)
    assert torch.equal(enc(x), back(x))
    # saving again replaces the folder as a whole
    enc2 = DMCVBEncoder(in_channels=9, image_size=64, embed_dim=16)
    save_encoder(enc2, path)
    assert torch.equal(load_encoder(path)(x), enc2(x))


def test_checkpoint_errors(tmp_path):
    enc = ConvEncoder(1, 36, 8)
    path = save_encoder(enc, tmp_path / "ck")
    with pytest.raises(ValueError, match="holds a ConvEncoder, not a TEncoder"):
        load_encoder(path, expected_class="TEncoder")
    with pytest.raises(FileNotFoundError, match="not an encoder checkpoint"):
        load_encoder(tmp_path / "nothing")
    (path / "encoder.safetensors").write_bytes(b"\x00" * 20)
    with pytest.raises(ValueError, match="corrupted"):
        load_encoder(path)
    path = save_encoder(enc, tmp_path / "ck2")
    (path / "config.json").write_text("{not json")
    with pytest.raises(ValueError, match="corrupted"):
        load_encoder(path)
    path = save_encoder(enc, tmp_path / "ck3")
    cfg = json.loads((path / "config.json").read_text())
    cfg["kwargs"]["embed_dim"] = 9
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="do not fit"):
        load_encoder(path)
    cfg["class"] = "Unknown"
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="not a registered encoder"):
        load_encoder(path)


def test_user_encoders_register_and_reload(tmp_path):
    class Tiny(ImageEncoder):
        def __init__(self, in_channels=1, image_size=8, embed_dim=4):
            super().__init__(in_channels, image_size, embed_dim)
            self.net = torch.nn.Sequential(torch.nn.Flatten(), torch.nn.Linear(in_channels * image_size**2, embed_dim))

    with pytest.raises(TypeError, match="not a registered encoder"):
        save_encoder(Tiny(), tmp_path / "t")
    register_encoder(Tiny)
    try:
        enc = Tiny()
        x = torch.randint(0, 256, (2, 1, 8, 8), dtype=torch.uint8)
        assert torch.equal(load_encoder(save_encoder(enc, tmp_path / "t"))(x), enc(x))
    finally:
        ENCODERS.pop("Tiny")
    with pytest.raises(TypeError, match="ImageEncoder subclass"):
        register_encoder(torch.nn.Linear)
