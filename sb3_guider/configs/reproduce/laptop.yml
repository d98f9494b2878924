# guider reproduce --preset laptop: the paper's pipeline at a tenth of its training budget (3 x 50 k joint world
# steps, ~4-5 min per IQN run on one quiet core, IEQN ~3x that), 3 seeds, a full 10 x 10 evolution, 5 trials per
# condition of the paper's protocols (noisy: 50 episodes per method and seed). About 2-3 hours of CPU for one
# environment. The Maritime run is committed in reports/laptop/.
name: laptop
seeds: [0, 1, 2]
distill:
  snapshots: 12000
  epochs: 40
  behaviour: iapf
  seed: 0
train:
  algos: [iqn, pgm_iqn, ieqn]
  config: {maritime: ../train/iqn_maritime.yml, terrestrial: ../train/iqn_terrestrial.yml}
  timesteps: 762510        # slot steps = 3 x 50 k joint world steps on 21 slots
  stage_steps: 50000
  percentile: 90
  checkpoint_every: 250000
evolve:
  population: 10
  generations: 10
  trials: 10
  max_steps: 360
  workers: 2
  seed: 0
  checkpoint_seed: 0
  compare_trials: 20
evaluate:
  protocol: {maritime: ../eval/maritime.yml, terrestrial: ../eval/terrestrial.yml}
  trials: 5
  workers: 2
