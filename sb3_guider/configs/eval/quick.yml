# Tiny Maritime protocol for tests and demos: 3 and 5 robots, 5 trials, 120-step cap.
# Seeds: sb3_guider/evaluation/seeds.py (block 2900000 + 1000 x robots, 1000 seeds per condition).
name: quick
world: maritime
defaults:
  obstacles: 6
  vortices: 6
  min_start_goal: 40.0
  max_steps: 120
  trials: 5
conditions:
  - {robots: 3, seeds: [2903000, 2904000]}
  - {robots: 5, seeds: [2905000, 2906000]}
