# Evolved by `guider evolve`: individual g0-7, fitness 0.3883386938582251, metrics {'se': 0.058654559343222286, 'tsr': 0.8125, 'cr': 0.027918921356421357, 'act': 44.198815611471865, 'episodes': 80.0, 'seconds': 22.36, 'tuning_trials': 3.0}.
"""Multistep forward prediction: the smallest predicted gap over the next seconds at constant velocities."""


def risk_alpha(s) -> float:
    worst = 1000.0
    for t in (0.5, 1.0, 2.0):
        px = s.vx * t
        py = s.vy * t
        for o in s.obstacles:
            gap = math.hypot(o.x - px, o.y - py) - o.radius - s.robot_radius
            worst = min(worst, gap)
        for r in s.robots:
            gap = math.hypot(r.x + r.vx * t - px, r.y + r.vy * t - py) - 2.0 * s.robot_radius
            worst = min(worst, gap)
    if worst < 0.5:
        return 0.0
    return min(1.0, worst / 10.0)
