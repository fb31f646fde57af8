# The paper's data-quality study (Sec. V, Fig. 7), the base experiment: VEP pretrained on
# one kind of suboptimal data, PPO in every city. examples/studies/nav_data_quality.py runs it once
# per dataset (length bands < 400, 500-800, 1000-1400 steps with returns 12-15; episodes
# completing 10% of the route; 3- and 4-city data) and plots the cities side by side.
benchmark: nav
run_dir: runs/nav_quality
scale: paper
train_games: [WallStreet, UnionSquare]
test_games: [HudsonRiver, CMU, Allegheny, SouthShore]
rl_on_train_games: true
methods: [vep]
seeds: [0, 1, 2]
collect:
  frames_per_task: 500000
  chunk_frames: 50000
  policy: {kind: route, waypoints: 2}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 31250
  batch_size: 32
  encoder: {class: TEncoder, embed_dim: 512}
  optimizer: {name: adam, lr: 1.0e-4, betas: [0.5, 0.999]}
  checkpoint_every: 5000
train:
  ppo: {num_envs: 8, frames_per_batch: 20000, minibatch: 2000, epochs: 10, lr: 1.0e-4, total_frames: 20000000}
  eval_every: 1000000
  eval_episodes: 8
diagnostics: {}
