"""Head-on heading check: robots ahead that move towards us within a narrow cone make the agent cautious."""


def risk_alpha(s) -> float:
    alpha = 1.0
    for r in s.robots:
        if r.x > 0.0 and abs(r.y) < 3.0:
            towards = -(r.vx * r.x + r.vy * r.y) / max(r.distance, 0.01)
            if towards > 0.2:
                alpha = min(alpha, max(0.0, r.clearance / 12.0))
    for o in s.obstacles:
        if o.x > 0.0 and abs(o.y) < o.radius + 2.0:
            alpha = min(alpha, max(0.0, o.clearance / 8.0))
    return alpha
