#!/usr/bin/env bash
# GUIDER Fig. 4 on Terrestrial at a reduced budget: IQN vs PGM-IQN (P_thres 90), seeds 0-2, the curriculum of
# Table 1 compressed to 3 x 50 k joint world steps (762,510 slot steps on 21 slots), reference hyperparameters.
# Same settings as reports/fig4_maritime/run.sh (evaluations included). Every run resumes where it stopped.
#   PGM=/path/to/terrestrial/pgm.pt RUNS=results/fig4_terrestrial bash reports/fig4_terrestrial/run.sh
#   python reports/fig4_maritime/plot.py RUNS reports/fig4_terrestrial
set -euo pipefail
RUNS=${RUNS:-results/fig4_terrestrial}
PGM=${PGM:-results/distill_terrestrial/pgm.pt}
export OMP_NUM_THREADS=1
train() {  # name seed [extra flags]
  local name=$1 seed=$2; shift 2
  guider train --algo iqn --env terrestrial --config zoo_configs/train/iqn_terrestrial.yml --stage-steps 50000 \
    --timesteps 762510 --eval-every 25410 --eval-episodes 10 --checkpoint-every 250000 --seed "$seed" --out "$RUNS/${name}_s${seed}" "$@" \
    > "$RUNS/${name}_s${seed}.log" 2>&1
  echo "$(date -u +%H:%M:%S) done $name seed $seed"
}
mkdir -p "$RUNS"
for seed in 0 1 2; do
  train iqn "$seed"
  train pgm_iqn_p90 "$seed" --guidance "$PGM" --percentile 90
done
