# A CPU-sized navigation transfer: VEP vs a frozen random encoder, pretrained on Wall Street
# + Union Square demonstrations, PPO on the unseen CMU city (about half an hour on 2 cores).
#   vep experiment --config examples/configs/nav_smoke.yaml
benchmark: nav
run_dir: runs/nav_smoke
scale: smoke
train_games: [WallStreet, UnionSquare]
test_games: [CMU]
methods: [vep, random]
seeds: [0, 1]
collect:
  frames_per_task: 20000
  policy: {kind: route, waypoints: 2, length: [1, 400]}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 1500
  batch_size: 64
  encoder: {class: ConvEncoder, embed_dim: 64}
  optimizer: {lr: 1.0e-4}           # 1e-3 collapses the triplet embeddings on these RGB views
  checkpoint_every: 500
train:
  ppo: {num_envs: 8, frames_per_batch: 4096, minibatch: 512, epochs: 10, lr: 3.0e-4, total_frames: 98304}
  eval_every: 32768
  eval_episodes: 8
diagnostics: {frames_per_game: 3000, frames_per_task: 600}
