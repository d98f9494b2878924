# winner of the held-out re-score: ada
def risk_alpha(s):
    d = s.min_clearance
    return 1.0 if d >= 10.0 else max(0.001, d / 10.0)
