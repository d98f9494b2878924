"""Run the Terrestrial evaluation unit's `guider evaluate` argv (from --dry-run) with only the methods whose checkpoints
exist, into the unit's own folder: its units are content-keyed, so the full unit later reuses them.

Tidied copy of the ninth session's `/work/runs/t_eval_partial.py` (same logic, lint-clean)."""

import json
import os
import shlex
import subprocess
import sys

PRESET = "/work/main/zoo_configs/reproduce/paper.yml"
RUN = "/work/runs/paper"

plan = subprocess.run(
    ["guider", "reproduce", "--preset", PRESET, "--env", "terrestrial", "--dry-run", "--out", RUN],
    capture_output=True,
    text=True,
    check=True,
).stdout.splitlines()
# The plan prints each unit's name, then its command on the next line.
unit_line = next(k for k, line in enumerate(plan) if line.startswith("- terrestrial/evaluate"))
argv = shlex.split(plan[unit_line + 1].strip())[1:]
kept: list[str] = []
k = 0
while k < len(argv):
    if argv[k] == "--method-json":
        spec = json.loads(argv[k + 1])
        paths = [v for key, v in spec.get("kwargs", {}).items() if key in ("checkpoint", "program")]
        if all(os.path.isfile(p) for p in paths):
            kept += argv[k : k + 2]
        else:
            print("skip", spec["label"], spec.get("seed"), file=sys.stderr)
        k += 2
    else:
        kept.append(argv[k])
        k += 1
print("guider " + shlex.join(kept), file=sys.stderr)
sys.exit(subprocess.call(["guider", *kept]))
