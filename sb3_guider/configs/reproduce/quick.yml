# guider reproduce --preset quick: the whole pipeline in minutes on a 2-core laptop (what `make demo` runs).
# Far below the paper's budget: it shows every stage working end to end, not the paper's numbers.
# Relative paths are relative to this file.
name: quick
seeds: [0]
distill:
  snapshots: 3000
  epochs: 20
  behaviour: iapf
  seed: 0
train:
  algos: [iqn, pgm_iqn, ieqn]
  config: {maritime: ../train/quick.yml, terrestrial: ../train/quick.yml}
  timesteps: 152500        # slot steps: the 3 curriculum stages of 10 k joint world steps on 21 slots
  stage_steps: 10000
  n_slots: 21
  percentile: 90
  checkpoint_every: 50000
evolve:
  population: 6
  generations: 3
  trials: 4                # fitness episodes per program (12 robots, the densest scenario)
  max_steps: 240
  workers: 2
  seed: 0
  checkpoint_seed: 0
  compare_trials: 8
evaluate:
  protocol: {maritime: ../eval/quick.yml, terrestrial: ../eval/quick_terrestrial.yml}
  trials: 5
  workers: 2
