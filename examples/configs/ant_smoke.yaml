# A CPU-sized ant-maze transfer: VEP and TCN pretrained on trot demonstrations in empty7x7 +
# medium7x7a, PPO on the unseen easy7x7a maze, against a frozen random encoder; the encoder
# diagnostics and t-SNE maps on held-out data of the three mazes.
#   vep experiment --config examples/configs/ant_smoke.yaml
benchmark: ant
run_dir: runs/ant_smoke
scale: smoke
train_games: [empty7x7, medium7x7a]
test_games: [easy7x7a]
methods: [vep, tcn, random]
seeds: [0]
collect:
  frames_per_task: 6000
  chunk_frames: 6000
  workers: 2
  policy: {kind: trot, detour: 0.02, noise: 0.2}
  env_kwargs: {style: 2, max_steps: 600}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 600
  batch_size: 32
  frame_stack: 3
  encoder: {class: ConvEncoder, embed_dim: 64}
  optimizer: {lr: 1.0e-4}
  checkpoint_every: 300
train:
  env_kwargs: {style: 2, start_goal: fixed, max_steps: 600}
  ppo: {num_envs: 4, frames_per_batch: 2400, minibatch: 600, total_frames: 19200}
  eval_every: 9600
  eval_episodes: 4
  eval_max_steps: 600
# held-out trot data of all three mazes; t-SNE of VEP vs TCN vs random (Fig. 6)
diagnostics: {frames_per_game: 3000, frames_per_task: 600}
