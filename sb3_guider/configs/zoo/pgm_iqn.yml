# PGM-IQN (GUIDER phase 2): IQN whose exploration is guided by a Policy Guidance Model when it is uncertain, through
# the sb3_guider.guidance.PGMGuidance callback (rl-zoo3's `callback` key). Same hyperparameters as iqn.yml.
#   guider distill --env maritime --out results/distill_maritime        # writes results/distill_maritime/pgm.pt
#   python -m sb3_guider.zoo train --algo iqn --env guider/Maritime-v0 --conf-file zoo_configs/zoo/pgm_iqn.yml
#
# `pgm` is the PGM file (a path relative to the working directory); point it elsewhere by editing it here or with
#   -params "callback:[{'sb3_guider.guidance.PGMGuidance': {'pgm': 'path/to/pgm.pt', 'percentile': 90.0}}]"
# percentile is P_thres of the uncertainty trigger; see PGMGuidance for the other keys (window, lam_start, lam_end,
# mode, tau_fine, tau_coarse). The PGM is saved inside the model, so enjoy needs no PGM file. The guidance acts during
# collection only: evaluations and enjoy act unguided. Read iqn.yml for how the guider envs count slots and steps.

guider/Maritime-v0:
  n_timesteps: 7625000
  policy: 'MultiRobotPolicy'
  n_envs: 21
  env_kwargs:
    curriculum: paper
    stage_steps: 500000
  callback:
    - sb3_guider.guidance.PGMGuidance:
        pgm: results/distill_maritime/pgm.pt
        percentile: 90.0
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

#   guider distill --env terrestrial --out results/distill_terrestrial   # writes results/distill_terrestrial/pgm.pt
guider/Terrestrial-v0:
  n_timesteps: 7625000
  policy: 'MultiRobotPolicy'
  n_envs: 21
  env_kwargs:
    curriculum: paper
    stage_steps: 500000
  callback:
    - sb3_guider.guidance.PGMGuidance:
        pgm: results/distill_terrestrial/pgm.pt
        percentile: 90.0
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
