#!/usr/bin/env bash
# GUIDER Fig. 4 / Fig. 6 at a reduced budget: IQN vs PGM-IQN (P_thres 90) on Maritime, seeds 0-2, then
# PGM-IQN with P_thres 80 / 85 / 95 (seeds 0-1). The paper's curriculum of Table 1 compressed to 3 x 50 k joint world
# steps (762,510 slot steps on 21 slots; the paper: 3 x 0.5 M), reference hyperparameters otherwise.
# Every 25,410 slot steps (1,210 VecEnv steps, 30 times a run) the model plays 10 validation episodes of the current
# stage (RUNS/<run>/evaluations.csv: the mean evaluation reward of Fig. 4; evaluations do not change training).
# Every run resumes where it stopped (guider train checkpoints); the curves land in RUNS/<run>/curve.csv.
#   PGM=/path/to/pgm.pt RUNS=/work/runs/fig4 bash reports/fig4_maritime/run.sh
#   python reports/fig4_maritime/plot.py   # figures + summary.json from the curves
set -euo pipefail
RUNS=${RUNS:-results/fig4_maritime}
PGM=${PGM:-results/distill_maritime/pgm.pt}
TIMESTEPS=762510
export OMP_NUM_THREADS=1
train() {  # name seed [extra flags]
  local name=$1 seed=$2; shift 2
  guider train --algo iqn --env maritime --config zoo_configs/train/iqn_maritime.yml --stage-steps 50000 \
    --timesteps "$TIMESTEPS" --eval-every 25410 --eval-episodes 10 --checkpoint-every 250000 --seed "$seed" --out "$RUNS/${name}_s${seed}" "$@" \
    > "$RUNS/${name}_s${seed}.log" 2>&1
  echo "$(date -u +%H:%M:%S) done $name seed $seed"
}
mkdir -p "$RUNS"
for seed in 0 1 2; do
  train iqn "$seed"
  train pgm_iqn_p90 "$seed" --guidance "$PGM" --percentile 90
done
[ "${FIG6:-1}" = 1 ] || exit 0  # FIG6=0: Fig. 4 only
for seed in 0 1; do
  for p in 80 85 95; do
    train "pgm_iqn_p$p" "$seed" --guidance "$PGM" --percentile "$p"
  done
done
