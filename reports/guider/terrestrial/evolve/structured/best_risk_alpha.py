# the best state-dependent finalist of the held-out re-score: evolved:g1-0
LOW = 0.17301
HIGH = 0.93221
MID = 10.94067
SPEED = 0.28873

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.min_clearance, 100.0) - MID * max(0.2, s.speed / SPEED)) / 1.5))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
