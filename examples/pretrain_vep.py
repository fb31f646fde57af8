"""VEP pretraining in one file, composed from vep-torchrl pieces (CleanRL style).

Data -> Monte Carlo values (paper Eq. 3) -> value-matched triplets (Algorithm 1, a TorchRL
sampler) -> encoder -> Eq. 1 over every value-matched triplet among the batch's frames ->
a checkpoint that ``vep train`` and ``FrozenEncoder`` load. The settings at the top are
``vep pretrain method=vep``'s defaults (the sampler's and loss's of the ``vep`` method,
PretrainConfig's batch and optimiser; tests/test_examples.py holds them equal), so this file
trains the same encoder; ``vep pretrain`` adds checkpoints, resume, logs, the online probe
and DDP.

    python examples/pretrain_vep.py                        # the toy dataset, 500 steps
    python examples/pretrain_vep.py --dataset data/shooters --steps 4000 --out runs/vep_shooters/encoder
"""

import argparse
import dataclasses
from dataclasses import dataclass
from pathlib import Path

import torch
from tqdm import tqdm

from vep_torchrl import (
    ConvEncoder,
    OfflineDataset,
    TripletLoss,
    ValueTripletSampler,
    make_toy_dataset,
    save_encoder,
)


@dataclass
class Args:
    dataset: str = ""  # an OfflineDataset folder; empty: a fresh two-task toy dataset
    out: str = "runs/example_vep/encoder"  # the checkpoint folder: new or empty
    gamma: float = 0.95  # the authors' discount (values per reward segment)
    v_thresh: float = 0.1  # how close anchor and positive values must be, in the sampler and the mining
    margin: float = 0.2  # the hinge's margin, between L2-normalised embeddings
    batch_size: int = 64  # triplets per step: 192 frames, among which every value-matched triplet counts
    steps: int = 500  # optimiser steps (vep pretrain's default is 4,000, for real frames)
    lr: float = 1e-3  # Adam's learning rate (betas 0.9, 0.999)
    embed_dim: int = 64
    seed: int = 0

HELP = {"dataset": "an OfflineDataset folder (empty: a fresh two-task toy dataset)",
        "out": "the checkpoint folder: new or empty", "gamma": "the discount of the Monte Carlo values",
        "v_thresh": "how close in value an anchor and its positive must be", "margin": "the triplet hinge's margin",
        "batch_size": "triplets per step", "steps": "optimiser steps", "lr": "Adam's learning rate",
        "embed_dim": "the embedding's size", "seed": "seeds the weights and the sampler"}


def parse() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                            help=f"{HELP[f.name]} (default: {f.default!r})")
    return Args(**vars(parser.parse_args()))


def main(args: Args) -> None:
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SystemExit(f"error: {out} exists and is not an empty folder: give --out a new or empty folder.")
    torch.manual_seed(args.seed)
    ds = OfflineDataset.load(args.dataset) if args.dataset else make_toy_dataset(num_tasks=2, episodes_per_task=20, seed=args.seed)
    ds.add_values(gamma=args.gamma, reset_on_reward=True)  # "mc_value" in (0, 1]

    # the sampler draws [B, 3] indices: anchor, positive (value within v_thresh of g), negative
    rb = ds.as_replay_buffer(ValueTripletSampler(v_thresh=args.v_thresh), batch_size=args.batch_size,
                             generator=torch.Generator().manual_seed(args.seed))
    channels, size, _ = ds.frame_shape
    encoder = ConvEncoder(channels, size, args.embed_dim)
    # Eq. 1 over every (anchor, positive, negative) of the batch's 3B frames whose values
    # match within v_thresh (positive) or differ by more (negative), not only the sampler's B
    loss_module = TripletLoss(encoder, mining="batch_all", distance="euclidean", normalize=True, margin=args.margin,
                              v_thresh=args.v_thresh)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=args.lr)

    for step in (bar := tqdm(range(args.steps), desc="pretrain", disable=None)):  # quiet when not a terminal
        batch = rb.sample()  # a [B, 3] TensorDict of frames (uint8 pixels, values, tasks)
        loss = sum(v for k, v in loss_module(batch).items() if k.startswith("loss_"))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}")

    path = save_encoder(encoder, out, method="vep", step=args.steps, example=dataclasses.asdict(args))
    print(f"encoder written to {path}")


if __name__ == "__main__":
    main(parse())
