"""The GUIDER paper's published numbers, for the tables that put a run beside them (Table 3)."""

from __future__ import annotations

#: Table 3 columns: harness metric key and heading.
TABLE3_COLUMNS = (
    ("tsr", "TSR ↑"),
    ("isr", "ISR ↑"),
    ("cr", "CR ↓"),
    ("act", "ACT (s) ↓"),
    ("ec", "EC ↓"),
    ("time_ms", "Time (ms) ↓"),
)

#: The methods of Table 3 and Fig. 5 (labels as ``guider reproduce`` gives them).
TABLE3_METHODS = ("IAPF", "RVO", "IEQN", "ART-IQN", "Ada-IQN", "GUIDER")
#: The component-wise ablation of Fig. 8 (TSR against the number of robots, Maritime).
FIG8_METHODS = ("IQN", "GUIDER (w/o RA)", "GUIDER-Ada", "GUIDER-ART", "GUIDER")

# As printed (RL rows: mean ± SD over 5 seeds), in TABLE3_COLUMNS order.
_PAPER_ROWS = {
    "maritime": {
        "IAPF": "25.70% | 79.77% | 11.15% | 54.46 | 176.35 | 0.15",
        "RVO": "12.00% | 60.33% | 31.14% | 50.27 | 138.34 | 4.96",
        "IEQN": "27.50±6.93% | 76.23±4.12% | 20.45±2.95% | 44.93±9.90 | 130.10±23.50 | 2.39±0.08",
        "ART-IQN": "58.32±5.47% | 90.13±1.64% | 9.18±1.32% | 39.49±2.92 | 125.93±16.42 | 3.35±0.02",
        "Ada-IQN": "55.70±8.27% | 89.63±2.56% | 9.43±2.17% | 44.41±4.12 | 137.18±13.93 | 1.96±0.11",
        "GUIDER": "72.20±4.98% | 94.40±1.30% | 5.43±1.31% | 34.86±2.56 | 112.83±12.29 | 2.46±0.34",
    },
    "terrestrial": {
        "IAPF": "69.60% | 93.65% | 3.11% | 39.15 | 124.56 | 0.31",
        "RVO": "64.50% | 90.03% | 9.93% | 29.30 | 37.92 | 5.50",
        "IEQN": "53.80±23.12% | 87.64±8.37% | 8.62±2.46% | 34.65±5.88 | 93.31±22.57 | 2.70±0.09",
        "ART-IQN": "76.50±14.92% | 94.62±3.96% | 3.27±1.46% | 32.29±3.36 | 92.16±13.21 | 3.96±0.39",
        "Ada-IQN": "62.36±31.72% | 84.23±17.46% | 0.66±0.28% | 36.28±2.05 | 93.47±15.04 | 1.91±0.25",
        "GUIDER": "89.54±2.79% | 98.25±0.48% | 1.67±0.39% | 33.05±2.24 | 100.33±18.70 | 2.17±0.02",
    },
}

#: GUIDER Table 3: environment -> method -> metric key -> the printed value.
PAPER_TABLE3: dict[str, dict[str, dict[str, str]]] = {
    world: {
        method: dict(zip((key for key, _ in TABLE3_COLUMNS), text.split(" | "), strict=True)) for method, text in rows.items()
    }
    for world, rows in _PAPER_ROWS.items()
}


def paper_table3_markdown(world: str) -> str:
    """The paper's Table 3 rows of one environment as a Markdown table."""
    if world not in PAPER_TABLE3:
        raise ValueError(f"no paper numbers for {world!r}; choose from {sorted(PAPER_TABLE3)}")
    header = "| Method | " + " | ".join(title for _, title in TABLE3_COLUMNS) + " |"
    lines = [header, "|---" * (len(TABLE3_COLUMNS) + 1) + "|"]
    for method, row in PAPER_TABLE3[world].items():
        lines.append(f"| {method} | " + " | ".join(row[key] for key, _ in TABLE3_COLUMNS) + " |")
    return "\n".join(lines)
