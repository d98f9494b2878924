"""``guider restore REPORT_DIR RUN``: a committed report folder back into a run folder, to go on from it.

The inverse of ``guider collect``: the stages log, the PGMs and their validation, the evolved functions, each training
run's final model and learning curve, the evaluation tables and each evaluation's finished units
(``results.jsonl.parts/*.jsonl.gz`` -> ``results.jsonl``) go back to their places under RUN. Unit hashes are portable
(paths inside the run folder count relative to it, configurations by content), so ``guider reproduce --dry-run --out
RUN`` then shows those units as done, a new training seed trains only itself and an evaluation of more seeds plays
only the new ones. The report folder's own notes at its top (``README.md``, ``*.py``) are not copied.

Nothing is lost: a file that exists in RUN with other contents is a conflict, and then nothing is copied. A report
of a run that went on from another (``reports/guider`` from ``reports/paper``: the same training runs, then more
stages and rows) goes on top of it with ``--over``: its files replace RUN's, each evaluation keeps RUN's finished
units and gains the report's, and the stages logs are merged.

    guider restore reports/paper results/paper
    guider restore reports/guider results/paper --over
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def add_restore_parser(subparsers: Any) -> argparse.ArgumentParser:
    """
    Register the ``restore`` sub-command.

    :param subparsers: What ``ArgumentParser.add_subparsers()`` returned.
    """
    parser = subparsers.add_parser(
        "restore",
        help="put a committed report folder back into a run folder (finished units are then skipped)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("report", metavar="REPORT_DIR", help="the report folder, written by guider collect (reports/NAME)")
    parser.add_argument("run", metavar="RUN", help="the run folder to fill (created), then guider reproduce --out RUN")
    parser.add_argument(
        "--over", action="store_true", help="REPORT_DIR went on from the run RUN holds: lay it on top (see above)"
    )
    parser.set_defaults(func=restore_main)
    return parser


def restore_main(args: argparse.Namespace) -> int:
    """Restore and print what was written; a bad folder or a conflict raises ``ValueError`` (exit status 2)."""
    from sb3_guider.experiments.records import RestoreConflict, restorable_files, restore_run, run_folder_marks

    report, run = Path(args.report), Path(args.run)
    if not report.exists():
        raise ValueError(f"REPORT_DIR {report}: no such folder")
    if not report.is_dir():
        raise ValueError(f"REPORT_DIR {report}: not a folder")
    if run.exists() and not run.is_dir():
        raise ValueError(f"RUN {run}: not a folder")
    marks = run_folder_marks(report)
    if marks:
        raise ValueError(
            f"REPORT_DIR {report}: a run folder, not a report folder (it holds {marks[0]}, which guider collect "
            f"leaves out); did you mean guider collect {report} {run}?"
        )
    if not restorable_files(report):
        raise ValueError(f"REPORT_DIR {report}: not a report folder (nothing of a run in it; guider collect writes one)")
    try:
        written = restore_run(report, run, over=args.over)
    except RestoreConflict as error:
        shown = ", ".join(error.conflicts[:3]) + (f" and {len(error.conflicts) - 3} more" if len(error.conflicts) > 3 else "")
        raise ValueError(
            f"{len(error.conflicts)} file(s) of RUN {run} differ from REPORT_DIR {report}, nothing copied: {shown} "
            "(the run went on there, or another report was restored into it: restore into a new folder, or with "
            "--over when REPORT_DIR went on from what RUN holds)"
        ) from error
    print(f"{written} files written into {run}" + ("" if written else " (all of them were there already)"))
    return 0
