# guider reproduce --preset paper: the paper's settings (Table 1 curriculum of 3 x 0.5 M joint world steps,
# reference hyperparameters, 5 seeds, PGM on 20 k teacher labels, a 10 x 10 evolution, 100 trials per condition).
# Hours of CPU time: run it in pieces, e.g.
#   guider reproduce --preset paper --env maritime --stages distill train --seeds 0 1
#   guider reproduce --preset paper --env maritime --stages train --seeds 2 3 4
#   guider reproduce --preset paper --env maritime --stages evolve evaluate report
name: paper
seeds: [0, 1, 2, 3, 4]
distill:
  snapshots: 20000
  epochs: 40
  behaviour: iapf
  seed: 0
train:
  algos: [iqn, pgm_iqn, ieqn]
  config: {maritime: ../train/iqn_maritime.yml, terrestrial: ../train/iqn_terrestrial.yml}
  timesteps: 7625000       # slot steps = 3 x 0.5 M joint world steps on 21 slots
  stage_steps: 500000
  n_slots: 21
  percentile: 90
  checkpoint_every: 500000
evolve:
  population: 10
  generations: 10
  trials: 20
  max_steps: 360
  workers: 2
  seed: 0
  checkpoint_seed: 0       # the paper samples one Phase-1 checkpoint; we fix the first seed's PGM-IQN
  compare_trials: 50
evaluate:
  protocol: {maritime: ../eval/maritime.yml, terrestrial: ../eval/terrestrial.yml}
  trials: 100
  workers: 2
