# winner of the held-out re-score: best-constant
ALPHA = 0.25

def risk_alpha(s):
    return max(0.001, min(1.0, ALPHA))
