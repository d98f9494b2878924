# A real study of PGM-IQN's guidance settings on the Maritime curriculum (GUIDER Eq. 2-4; the paper fixes
# P_thres = 90 after Fig. 6's 80/85/90/95 sweep, tau_f/tau_c from the PGM and lambda 1.0 -> 0.1).
#   guider tune --config zoo_configs/tune/maritime.yml --pgm results/distill/pgm.pt --out results/tune
# Scale out: start the same command in more processes / on more machines with one --storage (see docs/tune.md).
# Every trial trains for the paper's full budget, so one trial costs as much as one `guider train` run.
description: P_thres, tau_f, tau_c and the lambda schedule of PGM-IQN, Maritime, Eq. 5 on the evolution's scenario
env: maritime
train_config: ../train/iqn_maritime.yml   # reference IQN hyperparameters (path relative to this file)
n_timesteps: 7625000                      # slot steps = the paper's 3 x 0.5 M joint world steps with 21 slots
n_slots: 21
stage_steps: 500000
n_trials: 40
objective: fitness                        # Eq. 5: TSR - 2 CR - 0.5 ACT/60 (maximised)

# deployed like the evolution's fitness: the highest-density scenario (12 robots, 4 obstacles, 6 vortices, 40 m,
# 360 steps), on the tuning seeds; the held-out re-check uses TUNING_HELDOUT_SEEDS
scenario: {robots: 12, obstacles: 4, vortices: 6, min_start_goal: 40.0, max_steps: 360}
chunks: 5
trials_per_chunk: 20
heldout_trials: 200
top_k: 5

# multivariate TPE models the pairs that act together (tau_f with tau_c, lambda's start with its end)
sampler: {n_startup_trials: 10, multivariate: true}
# no pruning before 5 trials have finished, nor on the first chunk of 20 episodes alone
pruner: {type: median, n_startup_trials: 5, n_warmup_steps: 1}

# The defaults (the first trial) must lie inside each range: percentile 90, tau_f/tau_c from the PGM file's config
# (0.8 unless distilled otherwise), lambda 1.0 -> 0.1 over all of training.
search_space:
  percentile: {low: 75.0, high: 97.0}
  tau_fine: {low: 0.5, high: 0.95}        # fine head: max over 9 actions (1/9 is uniform)
  tau_coarse: {low: 0.5, high: 0.95}      # coarse head: max over 3 lateral classes (1/3 is uniform)
  lam_start: {low: 0.5, high: 1.0}
  lam_end: {low: 0.0, high: 0.3}
  lam_end_fraction: {low: 0.25, high: 1.0}
  # further candidates, each one more dimension for TPE to learn (uncomment what the study should also tune):
  # window: {choices: [50, 100, 200]}     # W, the rolling window of U(s) (the paper's 100)
  # mode: {choices: [sign_safe, literal]}  # Eq. 4 as written vs. its sign-safe form
  # exploration_fraction: {low: 0.1, high: 0.5}
  # learning_rate: {low: 3.0e-5, high: 3.0e-4, log: true}
