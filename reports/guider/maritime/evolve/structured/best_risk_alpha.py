# best state-dependent finalist of the held-out re-score: evolved:g1-1
LOW = 0.1
HIGH = 0.4
MID = 4.0
WIDTH = 1.5

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.ttc_robot, s.ttc_obstacle, 100.0) - MID) / WIDTH))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
