"""Time to collision along the relative velocity: cautious when something closes in within a few seconds."""


def risk_alpha(s) -> float:
    ttc = 1000.0
    for o in s.obstacles:
        closing = (o.x * s.vx + o.y * s.vy) / max(o.distance, 0.01)
        if closing > 0.01:
            ttc = min(ttc, max(o.clearance, 0.0) / closing)
    for r in s.robots:
        rvx = s.vx - r.vx
        rvy = s.vy - r.vy
        closing = (r.x * rvx + r.y * rvy) / max(r.distance, 0.01)
        if closing > 0.01:
            ttc = min(ttc, max(r.clearance, 0.0) / closing)
    if ttc < 1.0:
        return 0.0
    return min(1.0, ttc / 8.0)
