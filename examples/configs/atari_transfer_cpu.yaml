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
  # PPO's setting, chosen on the baselines only (e2e and the frozen random encoder, on the
  # in-distribution DemonAttack; examples/studies/ppo_search.py, docs/study_transfer.md):
  # CleanRL's PPO for Atari (8 envs x 128 steps, 4 epochs of 4 minibatches, Adam 2.5e-4,
  # gamma 0.99) on 64-step sequences, the frozen stack standardised over random play, and a
  # lost life ending the training episode; the budget is 250k agent steps (1M frames), at
  # which the end-to-end agent has parted from the frozen random encoder
  threads: 1
  env_kwargs: {episodic_life: true}
  ppo: {total_frames: 250000, collector_workers: 0, lr: 2.5e-4, gamma: 0.99, epochs: 4, frames_per_batch: 1024,
        minibatch: 256, sequence_length: 64, embedding_norm: 4096}
  eval_every: 0
  eval_episodes: 8
  checkpoint_every: 50000
# two jobs side by side, one thread each: twice the work of one job on both cores
executor: ray
ray: {num_cpus: 2, max_parallel: 2}
