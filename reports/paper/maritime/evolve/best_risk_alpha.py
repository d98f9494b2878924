# Evolved by `guider evolve`: individual g0-0, fitness -0.04961240310077525, metrics {'tsr': 0.5, 'cr': 0.10416666666666667, 'act': 40.95348837209303, 'isr': 0.8958333333333334, 'time_ms': 0.22029094299063817}.
"""Ada-IQN's distance schedule: risk-neutral beyond 10 m of clearance, linearly more cautious below."""

THRESHOLD = 10.0


def risk_alpha(s) -> float:
    d = s.min_clearance
    if d > THRESHOLD:
        return 1.0
    return max(0.0, min(1.0, d / THRESHOLD))
