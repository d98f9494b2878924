# Evolved by `guider evolve`: individual g0-2, fitness 0.29636330567580565, metrics {'se': 0.06985816323906126, 'tsr': 0.7625, 'cr': 0.050023448773448775, 'act': 43.93077561327561, 'episodes': 80.0, 'seconds': 29.21, 'tuning_trials': 3.0}.
LOW = 0.1
HIGH = 0.4
MID = 4.0
WIDTH = 1.5

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.min_clearance, 100.0) - MID) / WIDTH))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
