# winner of the held-out re-score: best-constant
LOW = 0.15
HIGH = 0.6
MID = 20.0
WIDTH = 5.0
ALPHA = 0.25

def risk_alpha(s):
    z = max(-30.0, ALPHA)
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
