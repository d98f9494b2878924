# Evolved by `guider evolve`: individual g0-4, fitness 0.7321006794131795, metrics {'se': 0.015674338013435055, 'tsr': 0.9875, 'cr': 0.0013888888888888887, 'act': 30.314585137085135, 'episodes': 80.0, 'seconds': 11.23, 'tuning_trials': 3.0}.
LOW = 0.26376
HIGH = 0.82839
MID = 4.3081
WIDTH = 7.09353
GOAL = 6.65863

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.min_clearance, 100.0) - MID) / WIDTH + max(0.0, GOAL - s.goal_distance) / GOAL))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
