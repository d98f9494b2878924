"""``guider collect RUN REPORT_DIR``: the small artifacts of a run folder as a report folder, to commit.

Kept: the report and figures, evaluation tables and CSVs, learning curves, run configurations, PGM files and their
validation, evolved functions with their comparisons and lineage, each evaluation's finished units (``results.jsonl``
as gzipped parts in ``results.jsonl.parts/``: earlier parts keep their bytes as the file grows) and, with
``--models``, the final checkpoints. Left out: training checkpoints and replay buffers, TensorBoard logs, snapshots
and label stores, stale folders, ``results.json``. ``guider restore REPORT_DIR RUN`` puts it back.

    guider collect results/paper reports/paper --models
    guider collect results/paper/terrestrial/eval reports/paper/terrestrial/eval
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_collect_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``collect`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser(
        "collect",
        help="copy a run folder's small artifacts into a report folder (what gets committed)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("run", metavar="RUN", help="the run folder (guider reproduce --out RUN) or a folder inside it")
    parser.add_argument("report", metavar="REPORT_DIR", help="the report folder to write, e.g. reports/NAME (created)")
    parser.add_argument("--models", action="store_true", help="also copy each training run's final_model.zip")
    parser.set_defaults(func=collect_main)
    return parser


def collect_main(args: argparse.Namespace) -> int:
    """Collect and print what was written; a bad folder raises ``ValueError`` (exit status 2)."""
    from sb3_guider.experiments.records import collect_run

    run, report = Path(args.run), Path(args.report)
    if not run.exists():
        raise ValueError(f"RUN {run}: no such folder")
    if not run.is_dir():
        raise ValueError(f"RUN {run}: not a folder")
    if report.exists() and not report.is_dir():
        raise ValueError(f"REPORT_DIR {report}: not a folder")
    run_path, report_path = run.resolve(), report.resolve()
    if report_path == run_path or report_path.is_relative_to(run_path) or run_path.is_relative_to(report_path):
        raise ValueError(f"REPORT_DIR {report} and RUN {run} overlap: give a report folder outside the run folder")
    parts = sorted(p.relative_to(run) for p in run.rglob("*.parts") if p.is_dir())
    if parts and not (run / parts[0]).with_suffix("").is_file():
        raise ValueError(
            f"RUN {run}: a report folder, not a run folder (it holds {parts[0]}/); did you mean guider restore {run} {report}?"
        )
    written = collect_run(run, report, models=args.models)
    if written == 0:
        raise ValueError(f"RUN {run}: nothing to collect (no stages log, tables, curves or models in it)")
    size = sum(p.stat().st_size for p in report.rglob("*") if p.is_file())
    print(f"{written} files, {size / 1e6:.1f} MB in {report}")
    return 0
