"""
The README's Table 3 of a committed evaluation: this run's TSR, CR, ACT and Time beside the paper's, and TSR per seed.

Reads the evaluation folder's ``table.md`` (its "All conditions" table, as ``guider evaluate`` wrote it, with the
run's best / second marks) and ``episodes.csv`` (for the per-seed team success rates); the paper's columns come from
``sb3_guider.evaluation.paper``. Prints Markdown.

    python reports/paper/readme_table3.py reports/paper/maritime/eval maritime
"""

from __future__ import annotations

import argparse
import csv
from collections import defaultdict
from pathlib import Path

from sb3_guider.evaluation.paper import PAPER_TABLE3, TABLE3_COLUMNS
from sb3_guider.evaluation.report import HEADERS

#: The README's metrics; their headings are ``HEADERS`` in ``table.md`` and the paper's (``TABLE3_COLUMNS``) here.
README_METRICS = ("tsr", "cr", "act", "time_ms")
PAPER_HEADERS = dict(TABLE3_COLUMNS)


def _cells(line: str) -> list[str]:
    return [cell.strip() for cell in line.strip().strip("|").split("|")]


def all_conditions_rows(table_md: Path) -> list[dict[str, str]]:
    """The rows of the first table of ``table.md`` (all conditions), keyed by its headings."""
    lines = table_md.read_text().splitlines()
    head = next((i for i, line in enumerate(lines) if line.startswith("| Method |")), None)
    if head is None:
        raise ValueError(f"{table_md}: no table with a 'Method' column")
    headings = _cells(lines[head])
    rows = []
    for line in lines[head + 2 :]:
        if not line.startswith("|"):
            break
        rows.append(dict(zip(headings, _cells(line), strict=True)))
    return rows


def readme_table(rows: list[dict[str, str]], world: str) -> str:
    """This run beside the paper, one column pair per metric (``–`` where the paper has no row)."""
    paper = PAPER_TABLE3[world]
    header = "| Method | " + " | ".join(f"{PAPER_HEADERS[key]} | paper" for key in README_METRICS) + " |"
    lines = [header, "|---" * (1 + 2 * len(README_METRICS)) + "|"]
    for row in rows:
        method = row["Method"]
        cells = []
        for key in README_METRICS:
            cells += [row[HEADERS[key]], paper[method][key] if method in paper else "–"]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def tsr_per_seed(episodes_csv: Path) -> dict[str, dict[str, float]]:
    """Team success rate (%) per method label and training seed (``""`` for methods without one)."""
    outcomes: dict[tuple[str, str], list[int]] = defaultdict(list)
    with open(episodes_csv, newline="") as handle:
        for episode in csv.DictReader(handle):
            outcomes[(episode["label"], episode["method_seed"])].append(int(episode["team_success"]))
    per_seed: dict[str, dict[str, float]] = defaultdict(dict)
    for (label, seed), values in outcomes.items():
        per_seed[label][seed] = 100.0 * sum(values) / len(values)
    return per_seed


def main() -> None:
    """Parse the arguments and print the table and the per-seed TSR."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    parser.add_argument("folder", type=Path, help="an evaluation folder with table.md and episodes.csv")
    parser.add_argument("world", choices=sorted(PAPER_TABLE3), help="whose paper numbers to put beside the run's")
    args = parser.parse_args()
    print(readme_table(all_conditions_rows(args.folder / "table.md"), args.world))
    print()
    for label, seeds in tsr_per_seed(args.folder / "episodes.csv").items():
        if len(seeds) > 1:
            order = sorted(seeds, key=int)
            print(f"- TSR per seed ({' / '.join(order)}): {label} " + " / ".join(f"{seeds[s]:.1f}" for s in order) + " %")


if __name__ == "__main__":
    main()
