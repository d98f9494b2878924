# Evolved by `guider evolve`: individual g0-5, fitness 0.007894839390933139, metrics {'se': 0.08192928433876509, 'tsr': 0.575, 'cr': 0.0841729797979798, 'act': 47.851104121572874, 'episodes': 80.0, 'seconds': 36.16, 'tuning_trials': 3.0}.
LOW = 0.17301
HIGH = 0.93221
MID = 10.94067
SPEED = 0.28873

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.min_clearance, 100.0) - MID * max(0.2, s.speed / SPEED)) / 1.5))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
