# The in-domain half of the paper's ant-maze evaluation (Fig. 4): the two pretraining mazes,
# PPO in DMC-VB's unseen test style 1. Run after (or instead of) ant_transfer.yaml with the
# same data and pretraining settings; this run directory is its own.
benchmark: ant
run_dir: runs/ant_unseen_style
scale: paper
train_games: [empty7x7, medium7x7a]
test_games: [empty7x7, medium7x7a]
methods: [vep, tcn, vip, som, vr, random, e2e]
seeds: [0, 1, 2]
collect:
  frames_per_task: 1000000
  chunk_frames: 24000
  workers: 2
  policy: {kind: trot, detour: 0.02, noise: 0.2}
  env_kwargs: {style: [2, 3, 4, 5], start_goal: random}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 62500
  batch_size: 32
  frame_stack: 3
  encoder: {class: ConvEncoder, embed_dim: 64}
  optimizer: {name: adam, lr: 1.0e-4, betas: [0.5, 0.999]}
  checkpoint_every: 5000
train:
  env_kwargs: {style: 1, start_goal: fixed}   # the unseen style
  ppo: {total_frames: 5000000}
  eval_every: 240000
  eval_episodes: 8
  eval_max_steps: 1200
  checkpoint_every: 240000
diagnostics: {}
