#!/bin/bash
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
cd /work/runs
date -u +"t_train start %H:%M:%S" >> /work/runs/t_train.times
/usr/bin/time -v guider reproduce --preset /work/main/zoo_configs/reproduce/paper.yml --env terrestrial --stages train --jobs 2 --out /work/runs/paper > /work/runs/t_train.log 2>&1
date -u +"t_train end %H:%M:%S rc=$?" >> /work/runs/t_train.times
