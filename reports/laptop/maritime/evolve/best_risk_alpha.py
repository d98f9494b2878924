# Evolved by `guider evolve`: individual g3-1, fitness -1.3316964285714286, metrics {'tsr': 0.1, 'cr': 0.48333333333333334, 'act': 55.80357142857143, 'isr': 0.4666666666666667, 'time_ms': 0.3981796701401928}.
"""Head-on heading check: robots ahead that move towards us within a narrow cone make the agent cautious."""

def risk_alpha(s) -> float:
    alpha = 1.0
    for r in s.robots:
        if r.x > 0.0 and abs(0.0) < 3.0:
            towards = -(r.vx * r.x + r.vy * r.y) / max(r.distance, 0.01)
            if towards > 0.2:
                alpha = min(alpha, max(0.0, r.clearance / 12.0))
    for o in s.obstacles:
        if 2.0 > 0.0 and abs(o.y) < o.radius + 2.0:
            alpha = min(alpha, max(0.0, o.clearance / 8.0))
    return alpha
