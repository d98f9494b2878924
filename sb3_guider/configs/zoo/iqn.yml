# IQN (sb3_guider) hyperparameters for rl-zoo3. Run them through the wrapper, which registers the algorithm:
#   python -m sb3_guider.zoo train --algo iqn --env guider/Maritime-v0 --conf-file zoo_configs/zoo/iqn.yml
#   python -m sb3_guider.zoo enjoy --algo iqn --env guider/Maritime-v0 -f logs --n-envs 3 --no-render
#   python -m sb3_guider.zoo train --algo iqn --env CartPole-v1 --conf-file zoo_configs/zoo/iqn.yml
#
# Guider envs (one MultiRobotVecEnv, one slot per robot):
# - n_envs counts VecEnv SLOTS, and so do n_timesteps, --eval-freq, --save-freq and -n (SB3 timesteps are slot steps);
# - env_kwargs: NavigationEnv keywords (n_robots, n_obstacles, n_vortices, min_start_goal, map_size, rewards,
#   max_steps) plus curriculum (paper | reference) and stage_steps (joint world steps per paper stage); with a
#   curriculum the training env ignores the scenario keys;
# - the evaluation env (EvalCallback, --optimize) never runs the curriculum: it uses one world (rounded up from
#   --n-eval-envs to whole worlds) of the scenario in --eval-env-kwargs (default: 3 robots, 2 obstacles, 2 vortices,
#   the first paper stage). rl-zoo3 passes YAML env_kwargs to the training env only, --env-kwargs to both;
# - off-policy algorithms get the masked MultiRobotReplayBuffer by default;
# - robot episodes end every few steps with 21 slots, and the off-policy log_interval counts episodes: pass e.g.
#   --log-interval 100 to keep stdout readable.
# Train keys are IQN constructor arguments (learning_starts, target_update_interval and train_freq count
# transitions of all slots together), as in zoo_configs/train/iqn_*.yml for `guider train`.

# GUIDER Table 1, Maritime: 21 slots pack 7/4/3 worlds of 3/5/7 robots (stage 2: 4 x 5 robots + 1 padding slot);
# the paper's 3 stages x 0.5 M joint world steps are 1.5 M + 2.625 M + 3.5 M = 7,625,000 slot steps.
# Reference hyperparameters: Lin et al.'s IQN (RobustFieldAutonomyLab/Multi_Robot_Distributional_RL_Navigation).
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
  # Lin et al. update once per 4 joint world steps (12 / 20 / 28 transitions over the stages): 20 = 4 x 5 robots,
  # i.e. one gradient step per VecEnv step with 21 slots
  train_freq: 20
  gradient_steps: 1

# GUIDER Table 1, Terrestrial (no currents: the curriculum has no vortices), same hyperparameters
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

# Tuned: reaches a mean return of 400 within 40k steps (tests/iqn/test_cartpole.py, seed 0)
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
  policy_kwargs: "dict(torso_arch=[64], net_arch=[64])"
