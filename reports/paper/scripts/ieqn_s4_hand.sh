#!/bin/bash
# Terrestrial IEQN s4 by hand (the reproduce unit's exact command), started beside the orchestrator so that the
# longest unit does not run alone at the end; the orchestrator adopts it when it gets there (a finished run returns).
export PYTHONPATH=/work/wt_run8 OMP_NUM_THREADS=1 PATH=/work/main/.venv/bin:$PATH
cd /work/runs
date -u +"ieqn_s4 start %H:%M:%S" >> /work/runs/t_train.times
/usr/bin/time -v guider train --algo ieqn --env terrestrial --out /work/runs/paper/terrestrial/train/ieqn_s4 --config /work/main/zoo_configs/train/iqn_terrestrial.yml --seed 4 --tensorboard /work/runs/paper/terrestrial/tensorboard --timesteps 7625000 --stage-steps 500000 --n-slots 21 --checkpoint-every 500000 > /work/runs/paper/logs/terrestrial_train_ieqn_s4.hand.log 2>&1
date -u +"ieqn_s4 end %H:%M:%S rc=$?" >> /work/runs/t_train.times
