# IQN on the Terrestrial curriculum (GUIDER Table 1, no currents or drag), reference hyperparameters (the IQN defaults).
#   guider train --algo iqn --env terrestrial --config zoo_configs/train/iqn_terrestrial.yml --out results/train/iqn_terrestrial
# Keys: the IQN constructor's arguments, plus the run keys n_timesteps, n_slots, stage_steps (flags override them).
# YAML floats need a dot: 1.0e-4 (PyYAML reads 1e-4 as a string).

# Run: 21 slots pack 7/4/3 worlds of 3/5/7 robots; the paper's 3 stages x 0.5 M joint world steps (1.5 M) are
# 1.5 M + 2.625 M + 3.5 M = 7,625,000 SB3 timesteps (slot steps).
n_timesteps: 7625000
n_slots: 21
stage_steps: 500000

learning_rate: 1.0e-4
batch_size: 32
buffer_size: 1000000
learning_starts: 2000          # transitions (all slots together)
target_update_interval: 10000  # transitions
exploration_initial_eps: 0.6
exploration_final_eps: 0.05
exploration_fraction: 0.25
gamma: 0.99
max_grad_norm: 0.5
# Replay ratio: the reference does one batch-32 update per 4 joint world steps, i.e. one per 4 x robots transitions
# (12 / 20 / 28 over the stages). train_freq is one number of transitions for the whole run, so we take 20 =
# 4 x 5 robots, the middle stage and the mean robot count. With 21 slots IQN rounds it to one update per VecEnv
# step (21 transitions): 0.57x / 0.95x / 1.33x the reference's update rate in stages 1 / 2 / 3.
train_freq: 20
gradient_steps: 1
