# Tiny Terrestrial protocol for tests and demos (`guider reproduce --preset quick`): 3 and 5 robots, 5 trials,
# 120-step cap. Seeds: sb3_guider/evaluation/seeds.py (block 2700000 + 1000 x robots, 1000 seeds per condition).
name: quick_terrestrial
world: terrestrial
defaults:
  obstacles: 6
  vortices: 0
  min_start_goal: 40.0
  max_steps: 120
  trials: 5
conditions:
  - {robots: 3, seeds: [2703000, 2704000]}
  - {robots: 5, seeds: [2705000, 2706000]}
