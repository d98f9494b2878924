#!/usr/bin/env bash
# How good is the knowledge GUIDER distils, on the states where it is used? (reports/knowledge/README.md)
# 1. two more Maritime distillations, as the paper preset's (20 k snapshots, 40 epochs, PlannerTeacher labels, seed 0)
#    but with the snapshots driven by the planner itself and by the paper preset's IQN seed 0 instead of IAPF;
# 2. every PGM scored on every behaviour's held-out labels (cross_validate.py);
# 3. the teacher, the three PGMs (acting alone) and IAPF on the Maritime protocol, 10 trials per condition.
# Needs the paper preset's Maritime distillation in PAPER (its labels.sqlite and snapshots.npz are not committed:
# `guider reproduce --preset zoo_configs/reproduce/paper.yml --env maritime --stages distill --out $PAPER`).
set -euo pipefail
OUT=${OUT:-results/knowledge}
PAPER=${PAPER:-/work/runs/paper}
IQN=${IQN:-reports/paper/maritime/train/iqn_s0/final_model.zip}
export OMP_NUM_THREADS=1
COMMON="--env maritime --snapshots 20000 --epochs 40 --seed 0 --no-progress"
guider distill $COMMON --out "$OUT/distill_planner" --behaviour planner
guider distill $COMMON --out "$OUT/distill_iqn" --behaviour "$IQN"
python reports/knowledge/cross_validate.py iapf="$PAPER/maritime/distill" planner="$OUT/distill_planner" \
    iqn="$OUT/distill_iqn" > "$OUT/cross_validation.json"
pgm() { echo "{\"name\": \"pgm\", \"kwargs\": {\"path\": \"$1\"}, \"label\": \"$2\"}"; }
guider evaluate --protocol zoo_configs/eval/maritime.yml --trials 10 --workers 2 --out "$OUT/eval" --no-progress \
    --method-json '{"name": "planner", "kwargs": {"world": "maritime"}, "label": "PlannerTeacher"}' \
    --method-json "$(pgm "$PAPER/maritime/distill/pgm.pt" "PGM, IAPF states (paper preset)")" \
    --method-json "$(pgm "$OUT/distill_planner/pgm.pt" "PGM, planner states")" \
    --method-json "$(pgm "$OUT/distill_iqn/pgm.pt" "PGM, IQN states")" \
    --method-json '{"name": "iapf", "label": "IAPF"}'
