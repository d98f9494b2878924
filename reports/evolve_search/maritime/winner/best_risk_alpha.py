# winner of the held-out re-score: evolved:g0-6
LOW = 0.1
HIGH = 0.9
MID = 20.0
WIDTH = 5.0

def risk_alpha(s):
    z = max(-30.0, min(30.0, (MID - s.uncertainty) / WIDTH))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
