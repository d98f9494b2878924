#!/bin/bash
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
cd /work/runs
date -u +"t_eval_partial start %H:%M:%S" >> /work/runs/t_eval_partial.times
/usr/bin/time -v nice -n 10 python /work/runs/t_eval_partial.py >> /work/runs/t_eval_partial.out 2>&1
date -u +"t_eval_partial end %H:%M:%S rc=$?" >> /work/runs/t_eval_partial.times
