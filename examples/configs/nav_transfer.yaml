# The paper's navigation transfer (Sec. V, Fig. 3 right) at the authors' budgets: pretrain on
# Wall Street + Union Square demonstrations, train PPO on all six cities (in-distribution and
# the four unseen ones), every method, three seeds. The cities are procedural stand-ins for
# the StreetLearn imagery (docs/reference.md, City navigation); the MDP is the authors'.
# A long-running budget: each PPO run is 20M agent steps.
#   vep experiment --config examples/configs/nav_transfer.yaml
benchmark: nav
run_dir: runs/nav_transfer
scale: paper
train_games: [WallStreet, UnionSquare]
test_games: [HudsonRiver, CMU, Allegheny, SouthShore]
rl_on_train_games: true
methods: [vep, tcn, vip, som, vr, random, e2e]
seeds: [0, 1, 2]
collect:
  frames_per_task: 1000000
  chunk_frames: 50000
  # the authors' generator: shortest paths through two random waypoints from starts within
  # r = 5 hops of the source
  policy: {kind: route, waypoints: 2}
  env_kwargs: {start_radius: 5, milestones: 15}
values: {gamma: 0.95, reset_on_reward: true}
pretrain:
  steps: 62500                   # one pass over 2M frames at batch 32, as the authors
  batch_size: 32
  encoder: {class: TEncoder, embed_dim: 512}
  optimizer: {name: adam, lr: 1.0e-4, betas: [0.5, 0.999]}
  checkpoint_every: 5000
train:
  env_kwargs: {start_radius: 5, milestones: 15, max_steps: 700}
  ppo:                           # the authors' RLlib settings; the odometry joins the embeddings
    num_envs: 8
    frames_per_batch: 20000
    minibatch: 2000
    epochs: 10
    lr: 1.0e-4
    total_frames: 20000000
  eval_every: 1000000
  eval_episodes: 8
  checkpoint_every: 1000000
