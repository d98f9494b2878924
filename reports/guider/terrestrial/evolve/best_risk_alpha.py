# Evolved by `guider evolve`: individual g0-5, fitness 0.5034876875150313, metrics {'se': 0.05296702162071495, 'tsr': 0.8625, 'cr': 0.022884199134199132, 'act': 37.58926970598846, 'episodes': 80.0, 'seconds': 25.24, 'tuning_trials': 3.0}.
LOW = 0.17301
HIGH = 0.93221
MID = 10.94067
SPEED = 0.28873

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.min_clearance, 100.0) - MID * max(0.2, s.speed / SPEED)) / 1.5))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
