# GUIDER paper protocol, Terrestrial: 3-12 robots, 6 obstacles, no currents, 40 m, 360-step cap, 100 trials.
# Seeds: sb3_guider/evaluation/seeds.py (block 2200000 + 1000 x robots, 1000 seeds per condition).
name: terrestrial
world: terrestrial
defaults:
  obstacles: 6
  vortices: 0
  min_start_goal: 40.0
  max_steps: 360
  trials: 100
conditions:
  - {robots: 3, seeds: [2203000, 2204000]}
  - {robots: 4, seeds: [2204000, 2205000]}
  - {robots: 5, seeds: [2205000, 2206000]}
  - {robots: 6, seeds: [2206000, 2207000]}
  - {robots: 7, seeds: [2207000, 2208000]}
  - {robots: 8, seeds: [2208000, 2209000]}
  - {robots: 9, seeds: [2209000, 2210000]}
  - {robots: 10, seeds: [2210000, 2211000]}
  - {robots: 11, seeds: [2211000, 2212000]}
  - {robots: 12, seeds: [2212000, 2213000]}
