# GUIDER paper protocol, Maritime: 3-12 robots, 6 vortices, 6 obstacles, 40 m, 360-step cap, 100 trials.
# Seeds: sb3_guider/evaluation/seeds.py (block 2100000 + 1000 x robots, 1000 seeds per condition).
name: maritime
world: maritime
defaults:
  obstacles: 6
  vortices: 6
  min_start_goal: 40.0
  max_steps: 360
  trials: 100
conditions:
  - {robots: 3, seeds: [2103000, 2104000]}
  - {robots: 4, seeds: [2104000, 2105000]}
  - {robots: 5, seeds: [2105000, 2106000]}
  - {robots: 6, seeds: [2106000, 2107000]}
  - {robots: 7, seeds: [2107000, 2108000]}
  - {robots: 8, seeds: [2108000, 2109000]}
  - {robots: 9, seeds: [2109000, 2110000]}
  - {robots: 10, seeds: [2110000, 2111000]}
  - {robots: 11, seeds: [2111000, 2112000]}
  - {robots: 12, seeds: [2112000, 2113000]}
