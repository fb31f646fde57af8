"""PPO throughput with a frozen encoder against TorchRL's canonical PPO Atari setup.

The targets of docs/design.md (Performance targets), in agent steps per second (one step = 4 emulator frames),
all with the same game and the same number of envs, measured in this process:

- ``vep train`` with a frozen encoder (collection *and* PPO updates) runs >= 10x TorchRL's
  canonical PPO Atari setup (docs/reference.md, TorchRL 0.15 notes: end-to-end Nature CNN on four stacked
  frames, 1024 agent steps per batch, 3 epochs of 4 minibatches, Adam 2.5e-4), built here
  from TorchRL components;
- and >= 0.8x of stepping the envs plus the encoder forward alone (a bare loop over
  ale-py's vector env and the encoder, no TorchRL, no policy, no learning): the cost of
  everything PPO adds on top of what cannot be avoided.

Each round measures every setup once (steady state: collectors and envs are built and
warmed before the clock starts); the ratios are medians over rounds.

    python benchmarks/bench_ppo.py                       # Phoenix, 8 envs, 2 rounds
    python benchmarks/bench_ppo.py --encoder TEncoder --rounds 3 --json out.json
"""

from __future__ import annotations

import argparse
import functools
import platform
import statistics
import time

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.envs import CatFrames, Compose, RewardSum, TransformedEnv
from torchrl.modules import MLP, ActorValueOperator, ConvNet, ProbabilisticActor, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE
from tqdm import tqdm

from _common import write_results
from vep_torchrl.data.schema import package_versions
from vep_torchrl.envs import AtariShooterEnv
from vep_torchrl.models import build_encoder
from vep_torchrl.rl import PPO, PPOConfig


def bare_env_and_encoder(game: str, num_envs: int, encoder: nn.Module | None, steps: int, seed: int) -> float:
    """Agent steps/s of ale-py's vector env with random actions, plus the encoder forward."""
    shooter = AtariShooterEnv(game, num_envs)
    env, actions = shooter._ale, shooter._actions  # the bare ale-py AtariVectorEnv, same settings
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(10):
        env.step(actions[rng.integers(0, len(actions), num_envs)])
    start = time.perf_counter()
    with torch.no_grad():
        for _ in range(steps):
            obs, *_ = env.step(actions[rng.integers(0, len(actions), num_envs)])
            if encoder is not None:
                encoder(torch.from_numpy(obs))
    rate = steps * num_envs / (time.perf_counter() - start)
    shooter.close()
    return rate


class Ours:
    """``vep train``'s learner: frozen encoder in the env pipeline, embeddings in rollouts."""

    def __init__(self, game: str, num_envs: int, encoder: nn.Module, seed: int, workers: int):
        config = PPOConfig(num_envs=num_envs, total_frames=4096 * 10**5, seed=seed, collector_workers=workers)
        self.ppo = PPO(functools.partial(AtariShooterEnv, game, reward_clipping=True), encoder, config, name=game)
        self.batches = self.ppo.batches(config.total_frames)
        self.ppo.update(next(self.batches))  # warm-up

    def rate(self, batches: int) -> float:
        start, frames = time.perf_counter(), self.ppo.frames
        for _ in range(batches):
            self.ppo.update(next(self.batches))
        return (self.ppo.frames - frames) / (time.perf_counter() - start)

    def close(self) -> None:
        self.batches.close()


class Canonical:
    """TorchRL's sota-implementations/ppo/ppo_atari.py, scaled to agent steps: four stacked
    84x84 gray frames, Nature CNN (32-64-64, 8/4/3, strides 4/2/1) + 512 MLP shared by the
    actor and the critic, 1024 agent steps per batch, 3 epochs x 4 minibatches of 256,
    Adam 2.5e-4, GAE(0.99, 0.95), clip 0.1, entropy 0.01, grad norm 0.5."""

    def __init__(self, game: str, num_envs: int, seed: int):
        torch.manual_seed(seed)
        env = TransformedEnv(
            AtariShooterEnv(game, num_envs, reward_clipping=True),
            Compose(CatFrames(N=4, dim=-3, in_keys=["pixels"]), RewardSum()),
        )
        env.set_seed(seed)
        n_actions = int(env.action_spec.space.n)
        cnn = ConvNet(num_cells=[32, 64, 64], kernel_sizes=[8, 4, 3], strides=[4, 2, 1], activation_class=nn.ReLU)
        mlp = MLP(out_features=512, num_cells=[], activation_class=nn.ReLU, activate_last_layer=True)
        scale = _Scale()
        common = TensorDictModule(nn.Sequential(scale, cnn, mlp), in_keys=["pixels"], out_keys=["hidden"])
        common(env.reset())  # materialise the lazy layers
        policy = ProbabilisticActor(
            TensorDictModule(nn.Linear(512, n_actions), in_keys=["hidden"], out_keys=["logits"]),
            in_keys=["logits"],
            spec=env.full_action_spec["action"],
            distribution_class=torch.distributions.Categorical,
            return_log_prob=True,
        )
        value = ValueOperator(nn.Linear(512, 1), in_keys=["hidden"])
        model = ActorValueOperator(common, policy, value)
        self.actor, self.critic = model.get_policy_operator(), model.get_value_operator()
        self.loss = ClipPPOLoss(self.actor, self.critic, clip_epsilon=0.1, entropy_coeff=0.01, critic_coeff=1.0, loss_critic_type="l2")
        self.gae = GAE(gamma=0.99, lmbda=0.95, value_network=self.critic, average_gae=False)
        self.optimizer = torch.optim.Adam(self.loss.parameters(), lr=2.5e-4, eps=1e-5)
        self.collector = Collector(env, self.actor, frames_per_batch=1024, total_frames=-1, auto_register_policy_transforms=False)
        self.iterator = iter(self.collector)

    def _batch(self) -> int:
        data = next(self.iterator)
        with torch.no_grad():
            self.gae(data)
        flat = data.reshape(-1)
        for _ in range(3):
            for idx in torch.randperm(flat.numel()).split(256):
                out = self.loss(flat[idx])
                total = out["loss_objective"] + out["loss_critic"] + out["loss_entropy"]
                self.optimizer.zero_grad()
                total.backward()
                nn.utils.clip_grad_norm_(self.loss.parameters(), 0.5)
                self.optimizer.step()
        self.collector.update_policy_weights_()
        return data.numel()

    def rate(self, batches: int) -> float:
        start = time.perf_counter()
        frames = sum(self._batch() for _ in range(batches))
        return frames / (time.perf_counter() - start)

    def close(self) -> None:
        self.collector.shutdown()


class _Scale(nn.Module):
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x.float() / 255.0  # ToTensorImage's scaling


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--game", default="Phoenix")
    parser.add_argument("--envs", type=int, default=8)
    parser.add_argument("--encoder", default="ConvEncoder", help="the frozen encoder class (ConvEncoder, TEncoder)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--workers", type=int, default=2, help="MultiSyncCollector worker processes")
    parser.add_argument("--ours-batches", type=int, default=2, help="4096-step batches per round")
    parser.add_argument("--canonical-batches", type=int, default=1, help="1024-step batches per round")
    parser.add_argument("--bare-steps", type=int, default=400, help="vector-env steps per round for the bare loops")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json")
    args = parser.parse_args()

    torch.manual_seed(args.seed)
    spec = {"class": args.encoder, **({"embed_dim": 64} if args.encoder == "ConvEncoder" else {})}
    encoder = build_encoder(spec, (1, 84, 84)).eval().requires_grad_(False)
    learners = {
        "ours": Ours(args.game, args.envs, encoder, args.seed, workers=0),
        f"ours_{args.workers}w": Ours(args.game, args.envs, encoder, args.seed, workers=args.workers),
    }
    canonical = Canonical(args.game, args.envs, args.seed)
    canonical.rate(1)  # warm-up
    rows: dict[str, list[float]] = {"env": [], "env+encoder": [], **{k: [] for k in learners}, "canonical": []}
    for r in tqdm(range(args.rounds), desc="rounds"):
        rows["env"].append(bare_env_and_encoder(args.game, args.envs, None, args.bare_steps, args.seed + r))
        rows["env+encoder"].append(bare_env_and_encoder(args.game, args.envs, encoder, args.bare_steps, args.seed + r))
        for key, learner in learners.items():
            rows[key].append(learner.rate(args.ours_batches))
        rows["canonical"].append(canonical.rate(args.canonical_batches))
    for learner in (*learners.values(), canonical):
        learner.close()

    def ratio(a: str, b: str) -> float:
        return statistics.median(x / y for x, y in zip(rows[a], rows[b], strict=True))

    print(f"\n{args.game}, {args.envs} envs, frozen {args.encoder}; agent steps/s, median of {args.rounds} rounds")
    print(f"{'setup':<52} {'steps/s':>8} {'/canonical':>11} {'/env+enc':>9}")
    names = {
        "env": "ale-py vector env alone (random actions)",
        "env+encoder": "env + frozen encoder forward (bare loop)",
        "ours": "vep train, frozen encoder, Collector",
        f"ours_{args.workers}w": f"vep train, frozen encoder, MultiSyncCollector x{args.workers}",
        "canonical": "TorchRL canonical PPO Atari (e2e Nature CNN)",
    }
    for key, label in names.items():
        print(f"{label:<52} {statistics.median(rows[key]):>8.0f} {ratio(key, 'canonical'):>10.1f}x {ratio(key, 'env+encoder'):>8.2f}x")
    print("targets: vep train >= 10x canonical, >= 0.8x env+encoder")
    write_results(args.json, {
        "config": vars(args),
        "steps_per_s": rows,
        "ratios": {key: {"vs_canonical": ratio(key, "canonical"), "vs_env_plus_encoder": ratio(key, "env+encoder")} for key in learners},
        "targets": {"vs_canonical": 10.0, "vs_env_plus_encoder": 0.8},
        "machine": {"platform": platform.platform(), "cpus": torch.get_num_threads()},
        "versions": package_versions(),
    })


if __name__ == "__main__":  # the MultiSyncCollector's workers re-import this module
    main()
