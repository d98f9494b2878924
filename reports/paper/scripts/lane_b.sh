#!/bin/bash
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
cd /work/runs
/usr/bin/time -v guider train --algo iqn --env maritime --out /work/runs/paper/maritime/train/iqn_s4 --config /work/main/zoo_configs/train/iqn_maritime.yml --seed 4 --tensorboard /work/runs/paper/maritime/tensorboard --timesteps 7625000 --stage-steps 500000 --n-slots 21 --checkpoint-every 500000 > /work/runs/m_iqn_s4.log 2>&1
/usr/bin/time -v guider train --algo iqn --env terrestrial --out /work/runs/paper/terrestrial/train/iqn_s2 --config /work/main/zoo_configs/train/iqn_terrestrial.yml --seed 2 --tensorboard /work/runs/paper/terrestrial/tensorboard --timesteps 7625000 --stage-steps 500000 --n-slots 21 --checkpoint-every 500000 > /work/runs/t_iqn_s2.log 2>&1
