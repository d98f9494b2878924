"""The Maritime winner's inputs and outputs at deployment: `python reports/evolve_search/u_distribution.py`.

Plays the winner of `maritime/search.json` with checkpoint pgm_iqn_s2 on 3 x 1 evolution scenarios (4, 8, 12
robots; seed block 1 700 000, disjoint from the search's and the held-out blocks) and prints the percentiles of
`U(s)` and α, α near (< 3 m) and far (> 10 m) from anything, and the correlation of `U(s)` with the clearance.
"""

import json
from pathlib import Path

import numpy as np
import torch

from sb3_guider.evolution.search import EpisodeRunner, ScenarioSet
from sb3_guider.evolution.validation import deploy_unchecked

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]

if __name__ == "__main__":
    torch.set_num_threads(1)
    finals = json.loads((HERE / "maritime" / "search.json").read_text())["finalists"]
    source = next(f["source"] for f in finals["finalists"] if f["name"] == finals["winner"])
    seen = []

    def adapter():
        """The winner, recording (U(s), alpha, clearance) of every call."""
        risk = deploy_unchecked(source)
        inner = risk.fn

        def fn(s):
            value = inner(s)
            seen.append((s.uncertainty, value, s.min_clearance))
            return value

        risk.fn = fn
        return risk

    checkpoint = str(ROOT / "reports/paper/maritime/train/pgm_iqn_s2/final_model.zip")
    EpisodeRunner([checkpoint], ScenarioSet("maritime", 1, robots=(4, 8, 12), block=1_700_000)).run(adapter)
    u = np.array(seen)
    print(len(u), "decisions; U(s) percentiles 5/25/50/75/95:", np.percentile(u[:, 0], [5, 25, 50, 75, 95]).round(1))
    print("alpha percentiles 5/25/50/75/95:", np.percentile(u[:, 1], [5, 25, 50, 75, 95]).round(3))
    near, far = u[u[:, 2] < 3], u[u[:, 2] > 10]
    print(
        f"median alpha within 3 m: {np.median(near[:, 1]):.3f} ({len(near)}), "
        f"beyond 10 m: {np.median(far[:, 1]):.3f} ({len(far)})"
    )
    print(f"corr(U, min(clearance, 15)): {np.corrcoef(u[:, 0], np.minimum(u[:, 2], 15))[0, 1]:.3f}")
