"""The end-to-end baseline's PPO update: what one encoder pass per minibatch and sequences buy.

The end-to-end baseline (``vep train encoder=e2e``) trains the encoder with the heads, on the
same architecture as the frozen runs: each of the 4 stacked frames embedded, the embeddings
concatenated. Its updates, not the envs, set its cost. Measured on one rollout batch of a
real shooter (the same batch for every setup, one update each, after a warm-up), in
sample-epochs per second (samples of the batch times epochs, divided by the update's time):

- ``torchrl``: TorchRL's own composition, ``ClipPPOLoss(actor, critic)`` and ``GAE`` with the
  encoder inside both the actor and the critic, minibatches of shuffled steps: each head
  runs the encoder on all 4 frames of every sample;
- ``shared``: ``PPO.update`` with minibatches of shuffled steps: one encoder pass per
  minibatch feeds both heads, and GAE embeds each frame of the batch once;
- ``sequences``: ``PPO.update`` with ``ppo.sequence_length`` (64): minibatches of whole
  sequences, along which each frame is embedded once (``FrameStackEncoder.embed_sequences``);
- ``sequences_bf16``: the same under bfloat16 autocast (``amp=bf16``), whose speed depends on
  the CPU's bf16 support.

Ratios are against ``torchrl``, medians over rounds.

    python benchmarks/bench_e2e.py                      # Phoenix, 8 envs x 128 steps, 2 rounds
    python benchmarks/bench_e2e.py --rounds 3 --json benchmarks/results_bench_e2e.json
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import time

import torch
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from _common import write_results
from vep_torchrl.data.schema import package_versions
from vep_torchrl.models import build_encoder
from vep_torchrl.rl import PPO, PPOConfig
from vep_torchrl.suite import get_suite


def torchrl_update(ppo: PPO, data, epochs: int, minibatch: int) -> None:
    """One PPO update as TorchRL composes it: the encoder inside the actor and the critic."""
    gae = GAE(gamma=ppo.config.gamma, lmbda=ppo.config.lmbda, value_network=ppo.critic, average_gae=True)
    loss = ClipPPOLoss(ppo.actor, ppo.critic, clip_epsilon=ppo.config.clip_epsilon, entropy_coeff=ppo.config.entropy_coeff,
                       critic_coeff=ppo.config.critic_coeff, clip_value=ppo.config.clip_value)
    optimizer = torch.optim.Adam(loss.parameters(), lr=ppo.config.lr)
    with torch.no_grad():
        gae(data)
    flat = data.reshape(-1)
    for _ in range(epochs):
        order = torch.randperm(flat.numel())
        for start in range(0, flat.numel(), minibatch):
            out = loss(flat[order[start : start + minibatch]])
            optimizer.zero_grad(set_to_none=True)
            (out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]).backward()
            optimizer.step()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--game", default="Phoenix", help="the shooter whose frames the batch holds")
    p.add_argument("--envs", type=int, default=8, help="envs of the rollout batch")
    p.add_argument("--steps", type=int, default=128, help="steps per env of the rollout batch")
    p.add_argument("--minibatch", type=int, default=256, help="samples per minibatch")
    p.add_argument("--sequence", type=int, default=64, help="ppo.sequence_length of the sequences setups")
    p.add_argument("--epochs", type=int, default=1, help="epochs per timed update")
    p.add_argument("--rounds", type=int, default=2, help="rounds of every setup (the ratios are medians over rounds)")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--json", default=None, help="write the results to this JSON file")
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    make_env = get_suite("atari").make_env(args.game, {"reward_clipping": True}, None)
    encoder = build_encoder({"class": "ConvEncoder", "embed_dim": 64}, (1, 84, 84), source="the benchmark")
    frames = args.envs * args.steps
    config = PPOConfig(num_envs=args.envs, frames_per_batch=frames, minibatch=args.minibatch, epochs=args.epochs,
                       collector_workers=0, total_frames=frames)
    ppo = PPO(make_env, encoder, config, trainable_encoder=True)
    batch = next(ppo.batches(frames)).exclude("embedding_stack", ("next", "embedding_stack"))

    def ours(sequence: int, amp: torch.dtype | None):
        def run() -> None:
            ppo.config, ppo.amp = dataclasses.replace(config, sequence_length=sequence), amp
            ppo.update(batch.clone())
        return run

    setups = {
        "torchrl": lambda: torchrl_update(ppo, batch.clone(), args.epochs, args.minibatch),
        "shared": ours(0, None),
        "sequences": ours(args.sequence, None),
        "sequences_bf16": ours(args.sequence, torch.bfloat16),
    }
    rates: dict[str, list[float]] = {name: [] for name in setups}
    for run in setups.values():  # warm-up: kernels, allocator, oneDNN primitives
        run()
    for _ in range(args.rounds):
        for name, run in setups.items():
            start = time.perf_counter()
            run()
            rates[name].append(frames * args.epochs / (time.perf_counter() - start))
    base = statistics.median(rates["torchrl"])
    print(f"{args.game}, a batch of {args.envs} envs x {args.steps} steps, minibatch {args.minibatch}, "
          f"{args.threads} thread(s), {platform.processor() or platform.machine()}")
    print(f"{'setup':<16} {'sample-epochs/s':>16} {'x torchrl':>10}")
    results = {}
    for name, values in rates.items():
        median = statistics.median(values)
        results[name] = {"sample_epochs_per_s": median, "ratio_to_torchrl": median / base, "rounds": values}
        print(f"{name:<16} {median:>16.0f} {median / base:>10.2f}")
    write_results(args.json, {"args": vars(args), "results": results, "versions": package_versions()})


if __name__ == "__main__":
    main()
