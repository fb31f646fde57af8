# The paper's logged pretraining setup (SpaceInvaders + DemonAttack as sources), VEP against
# the two strongest baselines and a frozen random encoder on the four target games: a
# one-day budget on a many-core machine (each PPO run 2M agent steps).
#   vep experiment --config examples/configs/atari_two_sources.yaml
run_dir: runs/atari_two_sources
scale: paper
train_games: [SpaceInvaders, DemonAttack]
test_games: [Assault, BeamRider, Phoenix, Riverraid]
methods: [vep, tcn, vip, random]
seeds: [0, 1, 2]
collect:
  frames_per_task: 500000
  num_envs: 16
  policy: {kind: mixture, components: [{kind: random}, {kind: sticky, repeat: 0.8}], weights: [1, 1]}
pretrain:
  steps: 30000
  batch_size: 64
  optimizer: {name: adam, lr: 3.0e-4, betas: [0.5, 0.999]}
  checkpoint_every: 2000
train:
  ppo: {total_frames: 2000000}
  eval_every: 250000
  eval_episodes: 8
  checkpoint_every: 250000
