"""Figures and numbers of the reduced-budget Fig. 4 / Fig. 6 experiment (train the runs of README.md first).

    python reports/fig4_maritime/plot.py [RUNS [OUT]]   # RUNS: the runs' folder; OUT: default this script's folder
    python reports/fig4_maritime/plot.py results/fig4_terrestrial reports/fig4_terrestrial

Copies every finished run's ``curve.csv`` to ``OUT/curves/<run>.csv`` and its ``evaluations.csv`` (runs made with
``--eval-every``) to ``OUT/evaluations/<run>.csv`` (small, committed), then writes ``fig4_training.png`` (IQN vs
PGM-IQN at P_thres 90 on the training episodes, mean ± SD over seeds), ``fig4_evaluation.png`` (the same on the
periodic evaluations: mean evaluation reward, the paper's Fig. 4 left panel, with cumulative training successes),
``fig6_percentile.png`` (P_thres 80 / 85 / 90 / 95 vs IQN, over the seeds each setting has) and ``summary.json``
(final values per group and seed).
"""

import json
import shutil
import sys
from pathlib import Path

from guider_envs import paper_curriculum
from sb3_guider.evaluation.curves import curves_summary, plot_learning_curves

STAGE_STEPS = 50_000

if __name__ == "__main__":
    runs = Path(sys.argv[1] if len(sys.argv) > 1 else "results/fig4_maritime")
    HERE = Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent
    world = "Terrestrial" if "terrestrial" in HERE.name else "Maritime"
    curves, evaluations = HERE / "curves", HERE / "evaluations"
    curves.mkdir(exist_ok=True)
    for run in sorted(runs.glob("*_s[0-9]*")):
        if (run / "final_model.zip").is_file() and (run / "curve.csv").is_file():  # finished runs only
            shutil.copyfile(run / "curve.csv", curves / f"{run.name}.csv")
            if (run / "evaluations.csv").is_file():
                evaluations.mkdir(exist_ok=True)
                shutil.copyfile(run / "evaluations.csv", evaluations / f"{run.name}.csv")

    def group(prefix: str, folder: Path = curves) -> list[Path]:
        """The copied curves (or evaluations) of one setting, one per seed."""
        return sorted(folder.glob(f"{prefix}_s[0-9]*.csv"))

    stages = [stage.start_step for stage in paper_curriculum(stage_steps=STAGE_STEPS).stages]
    fig4 = {"IQN": group("iqn"), "PGM-IQN (P_thres 90)": group("pgm_iqn_p90")}
    title = f"{world}, 3 x 50 k joint world steps"
    plot_learning_curves(fig4, HERE / "fig4_training.png", stage_starts=stages, title=title)
    fig4_eval = {"IQN": group("iqn", evaluations), "PGM-IQN (P_thres 90)": group("pgm_iqn_p90", evaluations)}
    fig4_eval = {label: paths for label, paths in fig4_eval.items() if paths}
    if fig4_eval:
        metrics = ("eval_mean_return", "successes", "eval_cr")
        plot_learning_curves(fig4, HERE / "fig4_evaluation.png", metrics, stages, title, eval_groups=fig4_eval)
    fig6 = {"IQN": group("iqn")} | {f"P_thres {p}": group(f"pgm_iqn_p{p}") for p in (80, 85, 90, 95)}
    fig6 = {label: paths for label, paths in fig6.items() if paths}
    plot_learning_curves(fig6, HERE / "fig6_percentile.png", metrics=("mean_reward", "successes"), stage_starts=stages)
    summary = {
        "fig4": curves_summary(fig4, fig4_eval),
        "fig6": curves_summary(fig6),
        "runs": {label: [p.stem for p in paths] for label, paths in fig6.items()},
    }
    (HERE / "summary.json").write_text(json.dumps(summary, indent=2))
    means = {label: {k: v["mean"] for k, v in e.items() if isinstance(v, dict)} for label, e in summary["fig6"].items()}
    print(json.dumps(means, indent=2))
