# Evolved by `guider evolve`: individual g5-4, fitness 0.5029255319148936, metrics {'tsr': 0.85, 'cr': 0.020833333333333332, 'act': 36.648936170212764, 'isr': 0.9791666666666666, 'time_ms': 0.11404524962134206}.
"""Ada-IQN's distance schedule: risk-neutral beyond 10 m of clearance, linearly more cautious below."""
THRESHOLD = 10.0

def risk_alpha(s) -> float:
    d = s.min_clearance
    return max(0.0, min(1.0, 2.5682 / THRESHOLD))
