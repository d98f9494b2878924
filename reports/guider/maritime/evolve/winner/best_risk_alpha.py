# winner of the held-out re-score: evolved:g0-1
"""Ada-IQN's distance schedule: risk-neutral beyond 10 m of clearance, linearly more cautious below."""

THRESHOLD = 10.0


def risk_alpha(s) -> float:
    d = s.min_clearance
    if d > THRESHOLD:
        return 1.0
    return max(0.0, min(1.0, d / THRESHOLD))
