#!/bin/bash
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
cd /work/runs
/usr/bin/time -v guider train --algo iqn --env maritime --out /work/runs/paper/maritime/train/pgm_iqn_s4 --config /work/main/zoo_configs/train/iqn_maritime.yml --seed 4 --tensorboard /work/runs/paper/maritime/tensorboard --timesteps 7625000 --stage-steps 500000 --n-slots 21 --checkpoint-every 500000 --guidance /work/runs/paper/maritime/distill/pgm.pt --percentile 90 > /work/runs/m_pgm_iqn_s4.log 2>&1
/usr/bin/time -v guider train --algo ieqn --env maritime --out /work/runs/paper/maritime/train/ieqn_s4 --config /work/main/zoo_configs/train/iqn_maritime.yml --seed 4 --tensorboard /work/runs/paper/maritime/tensorboard --timesteps 7625000 --stage-steps 500000 --n-slots 21 --checkpoint-every 500000 > /work/runs/m_ieqn_s4.log 2>&1
