"""Where a run computes (``device``) and at what precision (``amp``), shared by ``vep
pretrain``, ``vep train``, ``vep evaluate``, the online probe and agents that collect data
(docs/devices.md).

``device`` is ``auto``, ``cpu``, ``cuda``, ``cuda:N`` or ``mps``. ``auto`` is CUDA where
``torch.cuda.is_available()``, else the CPU: MPS is never picked by itself, since not every
operation these runs use has an MPS kernel; ask for it with ``device=mps``. ``cuda`` without
an index is the process's local GPU (``LOCAL_RANK`` under ``torchrun``, else GPU 0). A
device that this machine does not have is an error naming the config key, never a silent
fallback to the CPU.

``amp`` is ``off``, ``bf16`` (bfloat16 autocast: CUDA GPUs that support it, and the CPU) or
``fp16`` (float16 autocast with a gradient scaler, ``torch.amp.GradScaler``: CUDA only).
YAML reads a bare ``off`` as ``false``, so ``false`` means off too.
"""

from __future__ import annotations

import contextlib
import os
import re
from typing import Any

import torch
from torch import nn

__all__ = [
    "AMP_MODES",
    "DEVICE_FORMS",
    "autocast",
    "check_amp",
    "check_device",
    "cuda_rng_state",
    "grad_scaler",
    "module_device",
    "resolve_amp",
    "resolve_device",
    "restore_cuda_rng_state",
    "to_device",
]

#: what a ``device`` key accepts, as error messages say it
DEVICE_FORMS = "auto, cpu, cuda, cuda:N (N a GPU index) or mps"
#: the ``amp`` settings and the autocast dtype of each
AMP_MODES: dict[str, torch.dtype | None] = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}

_DEVICE = re.compile(r"^(auto|cpu|mps|cuda(:\d+)?)$")


def check_device(spec: Any, key: str = "device") -> None:
    """Raise ``ValueError`` naming ``key`` unless ``spec`` is one of :data:`DEVICE_FORMS`.
    Only the spelling is checked (configs call it when they are read, on any machine: a run
    saved on a GPU machine is read back on a CPU one); :func:`resolve_device` checks that the
    machine has the device."""
    if not isinstance(spec, str) or not _DEVICE.match(spec):
        raise ValueError(f"{key} must be one of {DEVICE_FORMS}, got {spec!r}.")


def resolve_device(spec: str, key: str = "device") -> torch.device:
    """The ``torch.device`` that ``spec`` names on this machine (see the module docstring);
    ``ValueError`` naming ``key`` for a bad spelling or a device this machine lacks."""
    check_device(spec, key)
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec == "cpu":
        return torch.device("cpu")
    if spec == "mps":
        if not torch.backends.mps.is_available():
            raise ValueError(f"{key}=mps, and this machine has no usable MPS device (Apple GPU): use {key}=cpu or {key}=auto.")
        return torch.device("mps")
    if not torch.cuda.is_available():
        raise ValueError(f"{key}={spec}, and torch sees no CUDA GPU here (torch {torch.__version__}, CUDA build: "
                         f"{torch.version.cuda or 'none'}): use {key}=cpu or {key}=auto, or install a CUDA build of torch.")
    count = torch.cuda.device_count()
    index = int(spec.partition(":")[2]) if ":" in spec else int(os.environ.get("LOCAL_RANK", 0))
    if index >= count:
        raise ValueError(f"{key}={spec} names GPU {index}, and this machine has {count} (cuda:0 to cuda:{count - 1}).")
    return torch.device("cuda", index)


def check_amp(mode: Any, key: str = "amp") -> str:
    """``mode`` as one of :data:`AMP_MODES` (``False``, YAML's bare ``off``, is ``"off"``);
    ``ValueError`` naming ``key`` for anything else."""
    if mode is False:
        return "off"
    if not isinstance(mode, str) or mode not in AMP_MODES:
        raise ValueError(f"{key} must be one of {', '.join(AMP_MODES)} (mixed precision), got {mode!r}.")
    return mode


def resolve_amp(mode: str | bool, device: torch.device, key: str = "amp") -> torch.dtype | None:
    """The autocast dtype of ``mode`` on ``device`` (``None``: off); ``ValueError`` naming
    ``key`` where the device cannot run it."""
    mode = check_amp(mode, key)
    if mode == "fp16" and device.type != "cuda":
        # float16 without the range of bfloat16 needs the loss scaling that GPUs pay for; on
        # a CPU it is slower and less exact than bfloat16, so it is refused rather than run
        raise ValueError(f"{key}=fp16 (float16 with a gradient scaler) runs on CUDA GPUs only, and the device is {device}: "
                         f"use {key}=bf16 or {key}=off there.")
    if mode == "bf16" and device.type == "cuda" and not torch.cuda.is_bf16_supported():
        raise ValueError(f"{key}=bf16, and {torch.cuda.get_device_name(device)} has no bfloat16 support: use {key}=fp16 or {key}=off.")
    return AMP_MODES[mode]


def autocast(device: torch.device, dtype: torch.dtype | None):
    """``torch.autocast`` on ``device`` at ``dtype``, or a no-op context when ``dtype`` is None."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=dtype)


def grad_scaler(device: torch.device, dtype: torch.dtype | None) -> torch.amp.GradScaler:
    """The gradient scaler of a run: enabled for float16 only (a disabled scaler passes
    losses and steps through unchanged, and its state is a checkpoint entry all the same)."""
    return torch.amp.GradScaler(device.type, enabled=dtype is torch.float16)


def cuda_rng_state(device: torch.device) -> torch.Tensor | None:
    """The random-number state of ``device``'s generator when it is a CUDA GPU (draws made
    there, e.g. a loss's ``torch.randperm(device=...)`` or PPO's action samples, take it, not
    the CPU generator's ``torch.get_rng_state``), for a checkpoint; ``None`` elsewhere."""
    return torch.cuda.get_rng_state(device) if device.type == "cuda" else None


def restore_cuda_rng_state(state: torch.Tensor | None, device: torch.device) -> None:
    """Set ``device``'s generator to ``state`` from :func:`cuda_rng_state`; nothing when the
    device is not a CUDA GPU or ``state`` is ``None`` (the run was checkpointed on another
    device, or before checkpoints held it)."""
    if device.type == "cuda" and state is not None:
        torch.cuda.set_rng_state(state, device)


def module_device(module: nn.Module) -> torch.device:
    """Where ``module``'s parameters (else buffers) live; the CPU for a module with neither."""
    for tensor in (*module.parameters(), *module.buffers()):
        return tensor.device
    return torch.device("cpu")


def to_device(data, device: torch.device):
    """``data`` (a tensor or TensorDict) on ``device``: from pinned memory with a
    non-blocking copy on CUDA (the copy overlaps the work already queued on the GPU), as
    it is on the CPU."""
    if data.device == device:
        return data
    if device.type == "cuda":
        if isinstance(data, torch.Tensor):
            return data.pin_memory().to(device, non_blocking=True)
        return data.to(device, non_blocking_pin=True)
    return data.to(device)
