# winner of the held-out re-score: evolved:g1-7
LOW = 0.40436
HIGH = 0.54922
MID = 4.62519
WIDTH = 1.07764

def risk_alpha(s):
    z = max(-30.0, min(30.0, (MID - s.uncertainty) / WIDTH))
    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))
