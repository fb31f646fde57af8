# The paper's ant-maze transfer (Sec. V, Fig. 4): pretrain on empty7x7 + medium7x7a
# demonstrations in DMC-VB's training styles 2-5, then PPO (2x256 MLP on the 64-d embedding of
# 3 stacked steps of the 3 cameras, 20 epochs per update, 1200-step horizon) on the other
# five mazes, every method, three seeds. The in-domain mazes in the unseen style 1:
# examples/configs/ant_unseen_style.yaml. The v_thresh ablation (0.03, 0.07, 0.15):
#   for v in 0.03 0.07 0.15; do vep experiment --config examples/configs/ant_transfer.yaml \
#       methods=[vep] pretrain.sampler.v_thresh=$v run_dir=runs/ant_vthresh_$v; done
# Demonstrations of the second behaviour family, the PPO waypoint follower (docs/ant_maze.md;
# train it with `vep train env=antgoto:empty7x7 encoder=none checkpoint_every=100000
# keep_checkpoints=12 run_dir=runs/ant_goto`), at a "medium" checkpoint:
#   vep experiment --config examples/configs/ant_transfer.yaml run_dir=runs/ant_follower_data \
#       "collect.policy={kind: follower, run: runs/ant_goto, checkpoint: 405504}"
benchmark: ant
run_dir: runs/ant_transfer
scale: paper
train_games: [empty7x7, medium7x7a]
test_games: [easy7x7a, easy7x7b, easy7x7c, medium7x7b, medium7x7c]
methods: [vep, tcn, vip, som, vr, random, e2e]
seeds: [0, 1, 2]
collect:
  frames_per_task: 1000000
  chunk_frames: 24000
  workers: 2
  policy: {kind: trot, detour: 0.02, noise: 0.2}   # suboptimal: detours and action noise
  env_kwargs: {style: [2, 3, 4, 5], start_goal: random}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 62500                   # one pass over 2M frames at batch 32
  batch_size: 32
  frame_stack: 3                 # 27-channel inputs, as the paper's encoder
  encoder: {class: ConvEncoder, embed_dim: 64}
  optimizer: {name: adam, lr: 1.0e-4, betas: [0.5, 0.999]}
  checkpoint_every: 5000
train:
  env_kwargs: {style: 2, start_goal: fixed}   # start and goal fixed per seed for RL, as the paper
  ppo: {total_frames: 5000000}
  eval_every: 240000
  eval_episodes: 8
  eval_max_steps: 1200
  checkpoint_every: 240000
diagnostics: {}                  # the diagnostics embed single frames, not 27-channel stacks
