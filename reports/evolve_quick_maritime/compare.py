"""Fitness (Eq. 5) of the evolved function against Ada-IQN's rule and constant alpha, on the same fitness scenarios.

Run after ``guider evolve --env maritime --checkpoint reports/quick_iqn/iqn_maritime_quick.zip
--out reports/evolve_quick_maritime --generations 4 --trials 8 --workers 2 --seed 0``:

    python reports/evolve_quick_maritime/compare.py
"""

import json
from pathlib import Path

from sb3_guider.evolution.compare import compare_risk_functions
from sb3_guider.evolution.fitness import DeploymentFitness

HERE = Path(__file__).parent

if __name__ == "__main__":
    fitness = DeploymentFitness("reports/quick_iqn/iqn_maritime_quick.zip", "maritime", trials=8, workers=2)
    out = compare_risk_functions((HERE / "best_risk_alpha.py").read_text(), fitness)
    (HERE / "comparison.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out, indent=2))
