"""Evaluation harness: protocols, methods, parallel resumable runs, the paper's metrics, tables and plots.

``evaluate(methods, protocol, workers=...)`` runs every method on the identical scenarios of a protocol
(``zoo_configs/eval/*.yml``) and returns :class:`EvaluationResults`; :func:`write_report` writes the CSV/JSON
files, the Markdown tables (paper Table 3 format) and the figures. ``guider evaluate`` does both.
:class:`GuiderEvalCallback` logs the same metrics on validation scenarios during training.
"""

from sb3_guider.evaluation.callback import EVAL_COLUMNS, GuiderEvalCallback, read_evaluations
from sb3_guider.evaluation.methods import (
    MethodSpec,
    Predictor,
    as_spec,
    build_behaviour,
    method_factory,
    register_method,
    registered_methods,
)
from sb3_guider.evaluation.metrics import METRICS, EpisodeRecord, Summary, condition_metrics, summarise
from sb3_guider.evaluation.protocol import Condition, Protocol, load_protocol, protocol_from_dict
from sb3_guider.evaluation.report import (
    markdown_report,
    markdown_table,
    plot_metrics_vs_robots,
    plot_trajectories,
    write_report,
    write_tables,
)
from sb3_guider.evaluation.results import EvaluationResults
from sb3_guider.evaluation.runner import (
    RESULTS_FILE,
    WorkUnit,
    episode_record,
    evaluate,
    read_results,
    run_episode,
    run_unit,
    work_units,
)

__all__ = [
    "EVAL_COLUMNS",
    "METRICS",
    "RESULTS_FILE",
    "Condition",
    "EpisodeRecord",
    "EvaluationResults",
    "GuiderEvalCallback",
    "MethodSpec",
    "Predictor",
    "Protocol",
    "Summary",
    "WorkUnit",
    "as_spec",
    "build_behaviour",
    "condition_metrics",
    "episode_record",
    "evaluate",
    "load_protocol",
    "markdown_report",
    "markdown_table",
    "method_factory",
    "plot_metrics_vs_robots",
    "plot_trajectories",
    "protocol_from_dict",
    "read_evaluations",
    "read_results",
    "register_method",
    "registered_methods",
    "run_episode",
    "run_unit",
    "summarise",
    "work_units",
    "write_report",
    "write_tables",
]
