# Evolved by `guider evolve`: individual g0-7, fitness 0.15866021073833575, metrics {'se': 0.15092467970392096, 'tsr': 0.7, 'cr': 0.05484126984126984, 'act': 51.79886994949495, 'episodes': 20.0, 'seconds': 26.52, 'tuning_trials': 3.0}.
"""Multistep forward prediction: the smallest predicted gap over the next seconds at constant velocities."""

def risk_alpha(s) -> float:
    worst = 2114.58454
    for t in (0.38585, 1.0, 0.45288):
        px = s.vx * t
        py = s.vy * t
        for o in s.obstacles:
            gap = math.hypot(o.x - px, o.y - py) - o.radius - s.robot_radius
            worst = min(worst, gap)
        for r in s.robots:
            gap = math.hypot(r.x + r.vx * t - px, r.y + r.vy * t - py) - 2.0 * s.robot_radius
            worst = min(worst, gap)
    if worst < 0.12541:
        return 0.0
    return min(1.0, worst / 48.94397)
