# The paper's Atari transfer experiment at the authors' budgets (docs/reference.md, The authors' code and Atari):
# pretrain on five shooters, transfer to four unseen ones, every method, three seeds.
# A GPU-machine budget: each PPO run is 25M agent steps (~7 h at ~1000 steps/s on a 2-core
# CPU; frozen-encoder PPO is env-bound, so more CPU cores matter more than a GPU here).
#   vep experiment --config examples/configs/atari_paper.yaml
run_dir: runs/atari_paper
scale: paper
train_games: [AirRaid, Carnival, DemonAttack, NameThisGame, SpaceInvaders]
test_games: [Assault, BeamRider, Phoenix, Riverraid]
methods: [vep, tcn, vip, som, vr, random, e2e]
seeds: [0, 1, 2]
# each seed pretrains its own encoder (RUN/pretrain/<method>/seed_<s>) for its PPO runs, so
# the three seeds' spread covers pretraining too, not PPO alone (15 pretrainings, not 5).
# A run begun without this key is refused with it (it changes which encoder PPO reads):
# continue such a run with pretrain_per_seed=false.
pretrain_per_seed: true
rl_on_train_games: true          # in-distribution curves too, as in the paper's figures
collect:
  frames_per_task: 1000000       # the authors' files hold 1M frames each
  num_envs: 16
  chunk_frames: 50000
  # suboptimal, unlabeled: half the episodes uniform random, half sticky-random play
  policy: {kind: mixture, components: [{kind: random}, {kind: sticky, repeat: 0.8}], weights: [1, 1]}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 156250                  # one pass over 5M frames at batch 32, as the authors
  batch_size: 32
  encoder: {class: TEncoder, embed_dim: 512}
  optimizer: {name: adam, lr: 1.0e-4, betas: [0.5, 0.999]}
  checkpoint_every: 5000
train:
  ppo:                           # the authors' RLlib settings
    num_envs: 8
    frames_per_batch: 20000
    minibatch: 2000
    epochs: 10
    lr: 1.0e-4
    total_frames: 25000000
  eval_every: 1000000
  eval_episodes: 8
  checkpoint_every: 1000000
