# The paper's claim measured on a 2-core CPU: PPO on unseen shooters through frozen
# encoders pretrained on SpaceInvaders + DemonAttack (docs/study_transfer.md).
#   vep experiment --config examples/configs/atari_transfer_cpu.yaml
# It resumes where it stopped; games, methods and seeds may be added to a begun run.
# Pretraining uses the shipped defaults (PretrainConfig: 4,000 steps of 64, Adam 1e-3) with
# the online probe on 10% held-out source episodes; each seed pretrains its own encoder, so
# the seeds' spread covers pretraining as well as PPO.
run_dir: runs/atari_transfer_cpu
scale: paper
train_games: [SpaceInvaders, DemonAttack]
# Phoenix first (the paper's headline game), then Assault, then the rest
test_games: [Phoenix]
methods: [vep, vep_eq1, vr, tcn, random, e2e]
seeds: [0, 1, 2]
pretrain_per_seed: true
rl_on_train_games: false
collect:
  # the representation study's data: 300k frames per game, half the episodes uniform
  # random, half sticky-random play; one worker, so the same seed gives the same episodes
  frames_per_task: 300000
  num_envs: 8
  workers: 1
  policy: {kind: mixture, components: [{kind: random}, {kind: sticky, repeat: 0.8}], weights: [1, 1]}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  # PretrainConfig's defaults, written out: an experiment's own pretrain defaults are the
  # demo's smoke budget (300 steps)
  steps: 4000
  batch_size: 64
  checkpoint_every: 500
  threads: 1
  probe: {every: 1000, held_out: 0.1, frames_per_task: 2000}
diagnostics: {frames_per_game: 20000, frames_per_task: 2000}
train:
  # PPO's settings are chosen on the baselines (e2e, random) by examples/studies/ppo_search.py
  # and are not chosen yet: at 250k agent steps on SpaceInvaders no candidate learned
  # (docs/study_transfer.md). Until they are, this section holds the budget floor and the
  # authors' RLlib settings (PPOConfig's defaults), and no PPO run of this config is a result.
  threads: 1
  ppo: {total_frames: 250000, collector_workers: 0}
  eval_every: 0
  eval_episodes: 8
  checkpoint_every: 50000
