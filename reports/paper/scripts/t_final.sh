#!/bin/bash
# The Terrestrial evaluation unit over all five seeds (plays what results.jsonl lacks), then the report of both worlds.
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
P=/work/main/zoo_configs/reproduce/paper.yml
cd /work/runs
date -u +"t_final start %H:%M:%S" >> /work/runs/t_final.times
/usr/bin/time -v guider reproduce --preset $P --env terrestrial --stages evaluate --out /work/runs/paper > /work/runs/t_final.log 2>&1
date -u +"t_final evaluate end %H:%M:%S rc=$?" >> /work/runs/t_final.times
guider reproduce --preset $P --env both --stages report --out /work/runs/paper >> /work/runs/t_final.log 2>&1
date -u +"t_final report end %H:%M:%S rc=$?" >> /work/runs/t_final.times
