"""PPO through a frozen encoder on an Atari shooter, in one file (CleanRL style).

The env pipeline is composed by hand from TorchRL pieces: the shooter suite's env,
``FrozenEncoder`` + ``CatFrames`` (the policy sees the last four embeddings), ``Collector``,
``GAE`` and ``ClipPPOLoss``. ``vep train`` does the same with evaluation, checkpoints,
resume and multi-process collection.

    python examples/ppo_frozen_encoder.py --encoder runs/example_vep/encoder   # needs 84x84 frames
    python examples/ppo_frozen_encoder.py                                      # a frozen random encoder
"""

import argparse
import dataclasses
from dataclasses import dataclass

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import TransformedEnv
from torchrl.modules import ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm import tqdm

from vep_torchrl import ConvEncoder, encoder_transforms, load_encoder
from vep_torchrl.envs import AtariShooterEnv


@dataclass
class Args:
    game: str = "Phoenix"
    encoder: str = ""  # a checkpoint folder; empty: a frozen random ConvEncoder
    num_envs: int = 8
    total_frames: int = 40_960  # agent steps
    frames_per_batch: int = 4096
    epochs: int = 10
    minibatch: int = 512
    lr: float = 1e-4
    gamma: float = 0.95
    lmbda: float = 0.95
    clip_epsilon: float = 0.1
    entropy_coeff: float = 0.01
    max_grad_norm: float = 0.5
    seed: int = 0


HELP = {"game": "the shooter to train on", "encoder": "a checkpoint folder (empty: a frozen random ConvEncoder)",
        "num_envs": "envs stepped side by side", "total_frames": "agent steps to train for",
        "frames_per_batch": "agent steps per rollout batch", "epochs": "passes over each batch",
        "minibatch": "samples per gradient step", "lr": "Adam's learning rate", "gamma": "the discount",
        "lmbda": "GAE's lambda", "clip_epsilon": "PPO's ratio clip", "entropy_coeff": "the entropy bonus's weight",
        "max_grad_norm": "the gradient-norm clip", "seed": "seeds the envs and the weights"}


def parse() -> Args:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    for f in dataclasses.fields(Args):
        parser.add_argument(f"--{f.name.replace('_', '-')}", type=type(f.default), default=f.default,
                            help=f"{HELP[f.name]} (default: {f.default!r})")
    return Args(**vars(parser.parse_args()))


def main(args: Args) -> None:
    torch.manual_seed(args.seed)
    encoder = load_encoder(args.encoder) if args.encoder else ConvEncoder(1, 84, 64)
    # pixels -> "embedding" -> the last four stacked in "embedding_stack"; pixels dropped
    env = TransformedEnv(AtariShooterEnv(args.game, args.num_envs, reward_clipping=True), encoder_transforms(encoder))
    env.set_seed(args.seed)
    width, n_actions = env.observation_spec["embedding_stack"].shape[-1], env.action_spec.space.n

    actor = ProbabilisticActor(
        TensorDictModule(nn.Linear(width, n_actions), in_keys=["embedding_stack"], out_keys=["logits"]),
        in_keys=["logits"], spec=env.full_action_spec["action"], distribution_class=torch.distributions.Categorical,
        return_log_prob=True,
    )
    critic = ValueOperator(nn.Linear(width, 1), in_keys=["embedding_stack"])
    advantage = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic, average_gae=True)
    loss_module = ClipPPOLoss(actor, critic, clip_epsilon=args.clip_epsilon, entropy_coeff=args.entropy_coeff)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=args.lr)
    collector = Collector(env, actor, frames_per_batch=args.frames_per_batch, total_frames=args.total_frames,
                          auto_register_policy_transforms=False)

    scores = []
    bar = tqdm(total=args.total_frames, desc=f"ppo {args.game}", unit="frame", disable=None)  # quiet when not a terminal
    for data in collector:
        done = data["next", "done"].squeeze(-1)
        scores += data["next", "episode_return"][done].flatten().tolist()  # unclipped game scores
        with torch.no_grad():
            advantage(data)
        flat = data.reshape(-1)  # embeddings, not pixels: these epochs cost almost nothing
        for _ in range(args.epochs):
            for idx in torch.randperm(flat.numel()).split(args.minibatch):
                out = loss_module(flat[idx])
                loss = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(loss_module.parameters(), args.max_grad_norm)
                optimizer.step()
        collector.update_policy_weights_()
        bar.update(data.numel())
        if scores:
            bar.set_postfix(score=f"{sum(scores[-20:]) / len(scores[-20:]):.0f}")
    collector.shutdown()
    print(f"{len(scores)} episodes; mean score of the last 20: {sum(scores[-20:]) / max(len(scores[-20:]), 1):.1f}")


if __name__ == "__main__":
    main(parse())
