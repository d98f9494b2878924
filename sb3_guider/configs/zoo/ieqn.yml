# IEQN (sb3_guider: dual expectile-quantile regression on top of IQN) hyperparameters for rl-zoo3:
#   python -m sb3_guider.zoo train --algo ieqn --env guider/Maritime-v0 --conf-file zoo_configs/zoo/ieqn.yml
# The replay, exploration and target settings are IQN's reference values (iqn.yml, which also explains how the
# guider envs count slots and steps); quantile_loss_weight and quantile_loss_trains_expectiles are the
# reconstruction's defaults (see sb3_guider.ieqn.IEQN).

guider/Maritime-v0:
  n_timesteps: 7625000
  policy: 'MultiRobotPolicy'
  n_envs: 21
  env_kwargs:
    curriculum: paper
    stage_steps: 500000
  learning_rate: !!float 1e-4
  batch_size: 32
  buffer_size: 1000000
  learning_starts: 2000
  target_update_interval: 10000
  exploration_initial_eps: 0.6
  exploration_final_eps: 0.05
  exploration_fraction: 0.25
  gamma: 0.99
  max_grad_norm: 0.5
  train_freq: 20
  gradient_steps: 1
  quantile_loss_weight: 1.0
  quantile_loss_trains_expectiles: false

guider/Terrestrial-v0:
  n_timesteps: 7625000
  policy: 'MultiRobotPolicy'
  n_envs: 21
  env_kwargs:
    curriculum: paper
    stage_steps: 500000
  learning_rate: !!float 1e-4
  batch_size: 32
  buffer_size: 1000000
  learning_starts: 2000
  target_update_interval: 10000
  exploration_initial_eps: 0.6
  exploration_final_eps: 0.05
  exploration_fraction: 0.25
  gamma: 0.99
  max_grad_norm: 0.5
  train_freq: 20
  gradient_steps: 1
  quantile_loss_weight: 1.0
  quantile_loss_trains_expectiles: false

# IQN's CartPole settings plus the mapper head: reaches 200 within 40k steps (tests/ieqn/test_cartpole.py, seed 0)
CartPole-v1:
  n_timesteps: !!float 5e4
  policy: 'MlpPolicy'
  learning_rate: lin_2.3e-3
  batch_size: 64
  buffer_size: 100000
  learning_starts: 1000
  gamma: 0.99
  target_update_interval: 10
  train_freq: 64
  gradient_steps: 32
  exploration_fraction: 0.16
  exploration_initial_eps: 1.0
  exploration_final_eps: 0.04
  policy_kwargs: "dict(torso_arch=[64], net_arch=[64], mapper_arch=[64])"
