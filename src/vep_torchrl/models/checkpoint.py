"""Encoder checkpoints: ``encoder.safetensors`` + ``config.json`` in one folder (docs/design.md, Models and checkpoints).

Loading rebuilds the encoder from its registered class name and keyword arguments and
reads the weights with safetensors: no pickle, so a checkpoint can never run code.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save

from ..data.memmap_io import umask_mode, write_atomic
from ..data.schema import package_versions, strict_json
from ..files import read_json
from .encoders import ENCODERS, ImageEncoder

__all__ = ["CHECKPOINT_FORMAT", "load_encoder", "read_checkpoint_config", "save_encoder"]

CHECKPOINT_FORMAT = 1
WEIGHTS_FILE = "encoder.safetensors"
CONFIG_FILE = "config.json"


def save_encoder(encoder: ImageEncoder, path: str | os.PathLike, **extra: Any) -> Path:
    """Write ``encoder`` to the folder ``path`` (replaced atomically).

    ``extra`` entries (method, training config, dataset fingerprint, step, ...) are
    recorded in ``config.json`` beside the class, its arguments, the input shape and the
    package versions.

    Args:
        encoder: an encoder of a registered class (see
            :func:`~vep_torchrl.models.register_encoder`).
        path: the checkpoint folder; its parents are created, an existing one is replaced.
        **extra: JSON-serialisable entries added to ``config.json``.

    Returns:
        ``path``, as a :class:`~pathlib.Path`.

    Examples:
        >>> import os, tempfile
        >>> from vep_torchrl import ConvEncoder, save_encoder
        >>> from vep_torchrl.models import read_checkpoint_config
        >>> folder = os.path.join(tempfile.mkdtemp(), "encoder")
        >>> path = save_encoder(ConvEncoder(embed_dim=8), folder, step=100)
        >>> sorted(os.listdir(path)), read_checkpoint_config(path)["step"]
        (['config.json', 'encoder.safetensors'], 100)
    """
    if type(encoder).__name__ not in ENCODERS:
        raise TypeError(
            f"{type(encoder).__name__} is not a registered encoder: decorate it with "
            "vep_torchrl.models.register_encoder so that checkpoints can rebuild it."
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    config = {
        "format_version": CHECKPOINT_FORMAT,
        "class": type(encoder).__name__,
        "kwargs": encoder.config(),
        "input_shape": list(encoder.input_shape),
        "embed_dim": encoder.embed_dim,
        "versions": package_versions(),
        **extra,
    }
    state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
    weights = save(state)  # in memory first: its size is known, so a full disk is the one NoSpaceError line
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=f".{path.name}."))
    try:
        os.chmod(tmp, umask_mode(folder=True))  # mkdtemp makes it 0700: readable by its writer alone
        write_atomic(tmp / WEIGHTS_FILE, weights)
        write_atomic(tmp / CONFIG_FILE, strict_json(config, indent=2, default=str).encode())
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            path.rename(old)
            tmp.rename(path)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def read_checkpoint_config(path: str | os.PathLike) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint folder, with clear errors for broken ones.

    Args:
        path: a folder written by :func:`save_encoder`.

    Returns:
        the settings as a dict: ``"class"``, ``"kwargs"``, ``"input_shape"``,
        ``"embed_dim"``, ``"versions"``, ``"format_version"`` and the ``extra`` entries.

    Examples:
        >>> import os, tempfile
        >>> from vep_torchrl import ConvEncoder, save_encoder
        >>> from vep_torchrl.models import read_checkpoint_config
        >>> folder = os.path.join(tempfile.mkdtemp(), "encoder")
        >>> path = save_encoder(ConvEncoder(embed_dim=8), folder, method="vep")
        >>> config = read_checkpoint_config(path)
        >>> config["class"], config["kwargs"], config["input_shape"], config["method"]
        ('ConvEncoder', {'in_channels': 1, 'image_size': 84, 'embed_dim': 8}, [1, 84, 84], 'vep')
        >>> read_checkpoint_config(tempfile.mkdtemp())
        Traceback (most recent call last):
        ...
        FileNotFoundError: ... is not an encoder checkpoint: it needs config.json and encoder.safetensors ...
    """
    path = Path(path)
    file = path / CONFIG_FILE
    if not file.is_file() or not (path / WEIGHTS_FILE).is_file():
        raise FileNotFoundError(
            f"{path} is not an encoder checkpoint: it needs {CONFIG_FILE} and {WEIGHTS_FILE} "
            "(written by save_encoder or vep pretrain)."
        )
    try:
        config = read_json(file, what="encoder config")
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{file} is corrupted ({err}); re-export the checkpoint.") from err
    if not isinstance(config, dict):
        raise ValueError(f"{file} holds a JSON {type(config).__name__}, not an encoder's settings; it was not written by save_encoder.")
    for key in ("class", "kwargs"):
        if key not in config:
            raise ValueError(f"{file} has no {key!r} entry; it was not written by save_encoder.")
    if not isinstance(config["class"], str) or not isinstance(config["kwargs"], dict):
        raise ValueError(f"{file}: 'class' must be a name and 'kwargs' a mapping, got {config['class']!r} and "
                         f"{type(config['kwargs']).__name__}; the checkpoint is corrupted (re-export it).")
    return config


def load_encoder(
    path: str | os.PathLike, *, expected_class: str | type | None = None, map_location: str | torch.device = "cpu"
) -> ImageEncoder:
    """Rebuild the encoder saved in ``path`` (weights loaded strictly, eval mode not set) on
    ``map_location``. The weights are stored on the CPU whatever device trained them, so an
    encoder trained on a GPU loads on a machine without one, and back.

    Args:
        path: a folder written by :func:`save_encoder`.
        expected_class: refuse a checkpoint of another class (a name or the class).
        map_location: the device the encoder is moved to.

    Returns:
        the :class:`~vep_torchrl.models.ImageEncoder`, with the saved weights.

    Examples:
        >>> import os, tempfile
        >>> import torch
        >>> from vep_torchrl import ConvEncoder, load_encoder, save_encoder
        >>> _ = torch.manual_seed(0)
        >>> encoder = ConvEncoder(embed_dim=8)
        >>> path = save_encoder(encoder, os.path.join(tempfile.mkdtemp(), "encoder"))
        >>> loaded = load_encoder(path, expected_class=ConvEncoder)
        >>> g = torch.Generator().manual_seed(0)
        >>> frames = torch.randint(0, 256, (2, 1, 84, 84), dtype=torch.uint8, generator=g)
        >>> torch.equal(loaded(frames), encoder(frames))
        True
        >>> load_encoder(path, expected_class="TEncoder")
        Traceback (most recent call last):
        ...
        ValueError: ... holds a ConvEncoder, not a TEncoder.
    """
    config = read_checkpoint_config(path)
    name = config["class"]
    if expected_class is not None:
        expected = expected_class if isinstance(expected_class, str) else expected_class.__name__
        if name != expected:
            raise ValueError(f"{path} holds a {name}, not a {expected}.")
    if name not in ENCODERS:
        raise ValueError(
            f"{path} holds a {name}, which is not a registered encoder (known: {sorted(ENCODERS)}); "
            "import the module that registers it first."
        )
    try:
        encoder = ENCODERS[name](**config["kwargs"])
    except (TypeError, ValueError) as err:
        raise ValueError(f"{Path(path) / CONFIG_FILE}: a {name} cannot be built from its kwargs {config['kwargs']} ({err}); "
                         "the checkpoint is corrupted (re-export it).") from None
    try:
        state = load_file(str(Path(path) / WEIGHTS_FILE))  # read on the CPU, checked there, then moved
    except (SafetensorError, OSError) as err:
        raise ValueError(f"{Path(path) / WEIGHTS_FILE} is corrupted ({err}); re-export the checkpoint.") from err
    for key, tensor in state.items():
        if (tensor.is_floating_point() or tensor.is_complex()) and not bool(torch.isfinite(tensor).all()):
            raise ValueError(
                f"{Path(path) / WEIGHTS_FILE}: weight {key} holds NaN/inf values; the checkpoint is corrupt "
                "(re-export it, or retrain)"
            )
    try:
        missing, unexpected = encoder.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches
        raise ValueError(f"{path}: the weights do not fit a {name}({config['kwargs']}): {err}") from err
    if missing or unexpected:
        raise ValueError(
            f"{path}: the weights do not fit a {name}({config['kwargs']}): missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}."
        )
    return encoder.to(map_location)
