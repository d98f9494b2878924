# A laptop-sized study to try `guider tune` (a trial takes well under a minute on one core; 4 trials).
#   guider tune --config zoo_configs/tune/quick.yml --pgm results/distill/pgm.pt --out results/tune/quick
# Keys: sb3_guider/experiments/tuning.py (unknown keys are an error). Budgets count SLOT steps, as guider train does.
description: smoke study of the guidance settings (tiny budget; the numbers mean nothing)
env: maritime
train_config: ../train/quick.yml   # IQN hyperparameters of every trial (path relative to this file)
n_timesteps: 4200                  # slot steps per trial = 200 VecEnv steps of 21 slots
n_slots: 21
stage_steps: 200                   # joint world steps per curriculum stage: all three stages within the budget
n_trials: 4                        # the study's total (--total-trials overrides it)
objective: fitness                 # Eq. 5: TSR - 2 CR - 0.5 ACT/60 (maximised)

# deployment of the trained model: one condition, trial i of the study uses tuning seed TUNING_SEEDS.start + i
scenario: {robots: 5, obstacles: 4, vortices: 4, min_start_goal: 35.0, max_steps: 120}
chunks: 2                          # reports to the pruner per trial
trials_per_chunk: 3                # episodes per chunk
heldout_trials: 6                  # episodes of the held-out re-check (TUNING_HELDOUT_SEEDS)
top_k: 2                           # complete trials re-checked (plus the defaults trial)

sampler: {n_startup_trials: 2}
pruner: {type: median, n_startup_trials: 2, n_warmup_steps: 0}

# name: {low, high[, log][, step]} or {choices: [...]}; names: PGMGuidance's arguments or IQN's.
# The defaults (the first trial) must lie inside: percentile 90, tau_f/tau_c from the PGM file, lambda 1.0 -> 0.1.
search_space:
  percentile: {low: 75.0, high: 97.0}
  tau_fine: {low: 0.5, high: 0.95}
  tau_coarse: {low: 0.5, high: 0.95}
  lam_start: {low: 0.5, high: 1.0}
  lam_end: {low: 0.0, high: 0.3}
  lam_end_fraction: {low: 0.25, high: 1.0}
