# A laptop-sized smoke run (a few minutes on one core): short curriculum stages, small buffer, fast schedules.
#   guider train --algo iqn --env maritime --config zoo_configs/train/quick.yml --out results/train/quick
# Valid for IQN and IEQN (only keys both constructors accept).
n_timesteps: 50000      # slot steps (21 per VecEnv step)
n_slots: 21
stage_steps: 3000       # joint world steps per stage: all three stages within the budget

learning_rate: 1.0e-4
batch_size: 32
buffer_size: 50000
learning_starts: 1000
target_update_interval: 2000
exploration_initial_eps: 0.6
exploration_final_eps: 0.05
exploration_fraction: 0.25
gamma: 0.99
max_grad_norm: 0.5
train_freq: 20
gradient_steps: 1
