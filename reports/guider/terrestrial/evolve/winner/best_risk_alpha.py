# winner of the held-out re-score: evolved:g1-4
LOW = 0.26376
HIGH = 0.82839
MID = 4.3081
WIDTH = 7.09353
GOAL = 6.65863

def risk_alpha(s):
    z = max(-30.0, min(30.0, (min(s.min_clearance, 100.0) - MID) / WIDTH + max(0.0, GOAL - s.goal_distance) / GOAL))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
