"""
How well each distilled PGM predicts the teacher on the states of each behaviour policy.

Every ``distill`` folder given holds snapshots driven by one behaviour (IAPF, the planner itself, a trained IQN) and
their PlannerTeacher labels; each PGM is scored on the held-out 20 % of every folder (the split ``guider distill``
validates on, so no PGM has seen those labels): fine-head argmax accuracy over all states, and the paper's gated
coverage / accuracy at the PGM's thresholds. Prints JSON.

    python reports/knowledge/cross_validate.py NAME=DISTILL_DIR [NAME=DISTILL_DIR ...]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import torch as th

from sb3_guider.commands.distill import _labelled_split
from sb3_guider.guidance import PlannerTeacher, PolicyGuidanceModel, validate_pgm

th.set_num_threads(1)


def main() -> None:
    """Score every PGM on every folder's held-out labels; print JSON."""
    folders = dict(arg.split("=", 1) for arg in sys.argv[1:])
    teacher = PlannerTeacher()  # Maritime dynamics, the labels' teacher (its identity selects them in the store)
    held_out = {name: _labelled_split(Path(folder), teacher, seed=0)[1] for name, folder in folders.items()}
    result: dict[str, dict[str, dict[str, float]]] = {}
    for pgm_name, folder in folders.items():
        model = PolicyGuidanceModel.load(Path(folder) / "pgm.pt")
        for states, labels in held_out.items():
            report = validate_pgm(model, labels.obs, labels.actions)
            result.setdefault(f"PGM of {pgm_name} states", {})[f"on {states} states"] = {
                "n": len(labels.actions),
                "argmax_accuracy": round(100 * report["overall_fine_accuracy"], 2),
                "fine_coverage": round(100 * report["fine_coverage"], 2),
                "fine_accuracy": round(100 * report["fine_accuracy"], 2),
                "rejection": round(100 * report["rejection_rate"], 2),
            }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
