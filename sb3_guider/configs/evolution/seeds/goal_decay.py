"""Distance-based caution that decays near the goal, so the terminal approach is fast."""


def risk_alpha(s) -> float:
    d = s.min_clearance
    caution = max(0.0, 1.0 - min(d, 10.0) / 10.0)
    decay = min(1.0, s.goal_distance / 15.0)
    return max(0.0, min(1.0, 1.0 - caution * decay))
