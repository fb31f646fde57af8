"""Import a TorchRL memmap dataset folder (e.g. a ``MinariExperienceReplay`` or
``D4RLExperienceReplay`` root) into an :class:`OfflineDataset`, with no network.

TorchRL's offline datasets store one flat memmap TensorDict per dataset under
``<root>/<dataset_id>/``, with the image under ``"pixels"`` or ``"observation"`` and the
transition under ``("next", "reward" | "done" | "terminated" | "truncated")``. Actions and
any other keys are left out (VEP uses unlabeled data) unless named in ``extra_keys``.
Frames are copied in blocks of whole episodes, so memory stays bounded.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import torch
from tqdm.auto import tqdm

from ..dataset import OfflineDataset
from ..memmap_io import read_memmap
from ..schema import TaskInfo
from ..writer import OfflineDatasetWriter

__all__ = ["import_torchrl_dataset"]


def _to_nchw(px: torch.Tensor, channels_last: bool | None, key: str) -> torch.Tensor:
    if px.ndim == 3:
        return px.unsqueeze(1)
    if px.ndim != 4:
        raise ValueError(f"{key!r} has shape {tuple(px.shape)}; images need [N, C, H, W] or [N, H, W, C].")
    if channels_last is None:
        c_first, c_last = px.shape[1] in (1, 3, 4, 9), px.shape[-1] in (1, 3, 4, 9)
        if c_first == c_last:
            raise ValueError(
                f"cannot tell the channel axis of {key!r} {tuple(px.shape)}; pass channels_last=True or False."
            )
        channels_last = c_last
    return px.permute(0, 3, 1, 2) if channels_last else px


def import_torchrl_dataset(
    root: str | os.PathLike,
    path: str | os.PathLike,
    *,
    task: str | TaskInfo | None = None,
    pixels_key: str | None = None,
    channels_last: bool | None = None,
    extra_keys: Sequence[str] = (),
    block_frames: int = 50_000,
) -> OfflineDataset:
    """Import the memmap TensorDict at ``root`` into a new one-task dataset at ``path``.

    Args:
        root: the folder holding the dataset's ``meta.json`` (for TorchRL's datasets,
            ``<root>/<dataset_id>``).
        path: the new dataset folder.
        task: the task's name or :class:`TaskInfo` (default: the folder's name).
        pixels_key: the image key (default: ``"pixels"``, else ``"observation"``).
        channels_last: whether images are ``[N, H, W, C]`` (default: inferred).
        extra_keys: further per-frame keys to keep (e.g. ``"state"``).
        block_frames: frames copied at a time, in whole episodes (memory bound).

    Returns:
        the new :class:`OfflineDataset`, memory-mapped from ``path``.

    Examples:
        >>> import os
        >>> import tempfile
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from vep_torchrl import import_torchrl_dataset
        >>> source = os.path.join(tempfile.mkdtemp(), "pen-pixels-v0")
        >>> td = TensorDict({
        ...     "observation": torch.randint(0, 256, (6, 8, 8, 3), dtype=torch.uint8,
        ...                                  generator=torch.Generator().manual_seed(0)),  # [N, H, W, C]
        ...     "action": torch.zeros(6, 2),
        ...     "next": {"reward": torch.tensor([[0.0], [1.0], [0.0], [0.0], [0.0], [1.0]]),
        ...              "done": torch.tensor([[False], [True], [False], [False], [False], [True]])},
        ... }, batch_size=[6])
        >>> _ = td.memmap(source)
        >>> ds = import_torchrl_dataset(source, os.path.join(os.path.dirname(source), "ds"), task="Pen")
        >>> len(ds), ds.num_episodes, ds.task_names, ds.frame_shape
        (6, 2, ['Pen'], (3, 8, 8))
        >>> torch.equal(ds.data["pixels"], td["observation"].permute(0, 3, 1, 2)), "action" in ds.data.keys()
        (True, False)
    """
    root = Path(root)
    if not (root / "meta.json").exists():
        raise FileNotFoundError(
            f"{root} is not a TorchRL memmap dataset (no meta.json). For MinariExperienceReplay "
            "and D4RLExperienceReplay, pass <root>/<dataset_id>."
        )
    src = read_memmap(root)  # tensors only: nothing in the folder is unpickled or written
    keys = set(src.keys(include_nested=True, leaves_only=True))
    if pixels_key is None:
        pixels_key = next((k for k in ("pixels", "observation") if k in keys), None)
        if pixels_key is None:
            raise KeyError(f"{root} has neither 'pixels' nor 'observation'; pass pixels_key (keys: {sorted(map(str, keys))}).")
    elif pixels_key not in keys:
        raise KeyError(f"{root} has no key {pixels_key!r} (keys: {sorted(map(str, keys))}).")
    px = src.get(pixels_key)
    if px.dtype != torch.uint8:
        raise ValueError(
            f"{pixels_key!r} is {px.dtype} {tuple(px.shape)}, not uint8 images: VEP pretrains an "
            "encoder on pixels. Point pixels_key at the dataset's image observations."
        )
    for needed in (("next", "reward"), ("next", "done")):
        if needed not in keys:
            raise KeyError(f"{root} lacks {needed}; TorchRL datasets store the transition under 'next'.")
    missing = [k for k in extra_keys if k not in keys]
    if missing:
        raise KeyError(f"{root} has no key(s) {missing} (keys: {sorted(map(str, keys))}).")
    n = src.numel()
    done = src.get(("next", "done")).reshape(n, -1).any(-1)
    term = src.get(("next", "terminated")).reshape(n, -1).any(-1) if ("next", "terminated") in keys else done
    trunc = done & ~term
    if "episode" in keys:
        # Some datasets mark episode ends only through the episode id.
        ep = src.get("episode").reshape(-1)
        boundary = torch.zeros(n, dtype=torch.bool)
        boundary[:-1] = ep[1:] != ep[:-1]
        trunc = trunc | (boundary & ~done)
        done = term | trunc
    info = TaskInfo.coerce(task) if task is not None else TaskInfo(name=root.name)
    if info.env is None:
        info.env = f"torchrl dataset {root.name}"
    writer = OfflineDatasetWriter(
        path, [info], chunk_frames=block_frames, extra_metadata={"importer": "torchrl_memmap", "source": str(root)}
    )
    with writer:  # on an error the lock is released and the committed chunks stay
        ends = done.nonzero().squeeze(-1).tolist()
        if not ends or ends[-1] != n - 1:
            ends.append(n - 1)
        start = 0
        with tqdm(total=n, desc=f"import {info.name}", unit="frame") as progress:
            for e in ends:
                stop = e + 1
                if stop - start < block_frames and stop != n:
                    continue
                block = src[start:stop]
                writer.add_frames(
                    _to_nchw(block.get(pixels_key), channels_last, pixels_key).contiguous(),
                    block.get(("next", "reward")).reshape(-1),
                    terminated=term[start:stop],
                    truncated=trunc[start:stop],
                    extra={k: block.get(k) for k in extra_keys},
                    allow_open_end=True,  # a dataset that stops mid-episode: truncate it there
                )
                progress.update(stop - start)
                start = stop
        return writer.close()
