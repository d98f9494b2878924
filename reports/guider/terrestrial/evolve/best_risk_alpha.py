# Evolved by `guider evolve`: individual g0-6, fitness 0.7237323965097403, metrics {'se': 0.01741449454936869, 'tsr': 0.9875, 'cr': 0.0020833333333333333, 'act': 31.152112418831166, 'episodes': 80.0, 'seconds': 36.61, 'tuning_trials': 3.0}.
LOW = 0.40436
HIGH = 0.54922
MID = 4.62519
WIDTH = 1.07764

def risk_alpha(s):
    z = max(-30.0, min(30.0, (MID - s.uncertainty) / WIDTH))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
