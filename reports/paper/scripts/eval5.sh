#!/bin/bash
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
cd /work/runs
date -u +"eval5c start %H:%M:%S" >> /work/runs/eval_fill.times
/usr/bin/time -v guider reproduce --preset /work/main/zoo_configs/reproduce/paper.yml --env maritime --stages evaluate report --out /work/runs/paper > /work/runs/m_eval5.log 2>&1
date -u +"eval5c end %H:%M:%S" >> /work/runs/eval_fill.times
