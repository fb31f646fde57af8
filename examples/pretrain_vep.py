"""VEP pretraining in one file, composed from vep-torchrl pieces (CleanRL style).

Data -> Monte Carlo values (paper Eq. 3) -> value-matched triplets (Algorithm 1, a TorchRL
sampler) -> encoder -> triplet loss -> a checkpoint ``vep train`` and ``FrozenEncoder``
load. ``vep pretrain`` does the same with checkpoints, resume, logs and DDP.

    python examples/pretrain_vep.py                        # the toy dataset, 500 steps
    python examples/pretrain_vep.py --dataset data/shooters --steps 5000
"""

import argparse
import dataclasses
from dataclasses import dataclass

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
    out: str = "runs/example_vep/encoder"
    gamma: float = 0.95  # the authors' discount
    v_thresh: float = 0.1  # how close anchor and positive values must be
    margin: float = 1.0
    batch_size: int = 32
    steps: int = 500
    lr: float = 1e-3
    embed_dim: int = 64
    seed: int = 0


def parse() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default)
    return Args(**vars(parser.parse_args()))


def main(args: Args) -> None:
    torch.manual_seed(args.seed)
    ds = OfflineDataset.load(args.dataset) if args.dataset else make_toy_dataset(num_tasks=2, episodes_per_task=20, seed=args.seed)
    ds.add_values(gamma=args.gamma, reset_on_reward=True)  # "mc_value" in (0, 1]

    # the sampler draws [B, 3] indices: anchor, positive (value within v_thresh of g), negative
    rb = ds.as_replay_buffer(ValueTripletSampler(v_thresh=args.v_thresh), batch_size=args.batch_size,
                             generator=torch.Generator().manual_seed(args.seed))
    channels, size, _ = ds.frame_shape
    encoder = ConvEncoder(channels, size, args.embed_dim)
    loss_module = TripletLoss(encoder, margin=args.margin)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=args.lr, betas=(0.5, 0.999))

    for step in (bar := tqdm(range(args.steps), desc="pretrain")):
        batch = rb.sample()  # a [B, 3] TensorDict of frames (uint8 pixels, values, tasks)
        loss = sum(v for k, v in loss_module(batch).items() if k.startswith("loss_"))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % 50 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}")

    path = save_encoder(encoder, args.out, method="vep", step=args.steps, example=dataclasses.asdict(args))
    print(f"encoder written to {path}")


if __name__ == "__main__":
    main(parse())
