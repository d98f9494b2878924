"""Fitness (Eq. 5) of the evolved function against Ada-IQN's rule and constant alpha, on the same fitness scenarios.

Run after ``guider evolve --env maritime --checkpoint reports/quick_iqn/iqn_maritime_quick.zip
--out reports/evolve_quick_maritime --generations 4 --trials 8 --workers 2 --seed 0``:

    python reports/evolve_quick_maritime/compare.py
"""

import json
import time
from pathlib import Path

from guider_envs.observation import ObstacleView, RobotView, Situation
from sb3_guider.evolution import load_validated
from sb3_guider.evolution.fitness import DeploymentFitness

HERE = Path(__file__).parent
ADA = "def risk_alpha(s):\n    d = s.min_clearance\n    return 1.0 if d >= 10.0 else max(0.001, d / 10.0)\n"


def constant(alpha: float) -> str:
    """A program that always returns ``alpha``."""
    return f"def risk_alpha(s):\n    return {alpha}\n"


def situations() -> dict[str, Situation]:
    """Hand-made situations for a Table-2 style summary (robot frame, metres and m/s)."""

    def robot(x, y, vx, vy):
        d = (x * x + y * y) ** 0.5
        return RobotView(x, y, vx, vy, d, d - 1.6)

    def obstacle(x, y):
        d = (x * x + y * y) ** 0.5
        return ObstacleView(x, y, 1.0, d, d - 1.8)

    base = {"goal_x": 30.0, "goal_y": 0.0, "goal_distance": 30.0, "vx": 1.5, "vy": 0.0, "speed": 1.5}
    return {
        "predicted collision (robot head-on 3 m ahead)": Situation(**base, obstacles=(), robots=(robot(3.0, 0.0, -1.5, 0.0),)),
        "high risk (obstacle 2.5 m ahead)": Situation(**base, obstacles=(obstacle(2.5, 0.3),), robots=()),
        "nominal (nothing within 12 m)": Situation(**base, obstacles=(obstacle(12.0, 8.0),), robots=()),
        "nominal (open water)": Situation(**base, obstacles=(), robots=()),
    }


if __name__ == "__main__":
    best = (HERE / "best_risk_alpha.py").read_text()
    candidates = {"evolved": best, "ada": ADA}
    candidates.update({f"alpha={a}": constant(a) for a in (0.25, 0.5, 1.0)})
    fitness = DeploymentFitness("reports/quick_iqn/iqn_maritime_quick.zip", "maritime", trials=8, workers=2)
    scores = fitness(list(candidates.values()))
    table = {
        name: {"fitness": round(r.fitness, 4), **{k: round(v, 4) for k, v in r.metrics.items()}}
        for name, r in zip(candidates, scores, strict=True)
    }
    evolved = load_validated(best)
    alphas = {name: round(float(evolved.fn(s)), 3) for name, s in situations().items()}
    start = time.perf_counter()
    for _ in range(2000):
        evolved.fn(situations()["nominal (open water)"])
    per_call_us = (time.perf_counter() - start) / 2000 * 1e6
    out = {
        "fitness_same_scenarios": table,
        "evolved_alpha_in_situations": alphas,
        "evolved_per_call_us": round(per_call_us, 2),
    }
    (HERE / "comparison.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))
