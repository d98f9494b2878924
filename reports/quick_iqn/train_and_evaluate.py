"""A laptop-budget IQN run on Maritime, then IQN / Ada-IQN / ART-IQN / IAPF / RVO on the quick protocol.

Budget: 1.2 M slot steps on 21 slots (~250 k joint world steps) through a compressed paper curriculum (Table 1
stages of 85 k joint world steps each), reference hyperparameters except the replay ratio: one batch-32 update per
16 transitions (about one per 4 joint world steps at 3-5 robots, the reference ratio). One seed. This shows the
pipeline end to end; it is far below the paper's 1.5 M joint steps and 5 seeds.

    python reports/quick_iqn/train_and_evaluate.py
"""

import json
import time
from pathlib import Path

import torch as th

from guider_envs import paper_curriculum
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.evaluation import MethodSpec, evaluate, load_protocol, write_report

OUT = Path(__file__).parent
TIMESTEPS = 1_200_000

if __name__ == "__main__":
    th.set_num_threads(1)
    venv = MultiRobotVecEnv("maritime", curriculum=paper_curriculum(stage_steps=85_000), n_slots=21, seed=0)
    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, train_freq=16, seed=0, verbose=0)
    start = time.perf_counter()
    model.learn(TIMESTEPS, log_interval=1000)
    train_s = time.perf_counter() - start
    checkpoint = OUT / "iqn_maritime_quick.zip"
    model.save(checkpoint)
    specs = ["iapf", "rvo"] + [
        MethodSpec(name, {"checkpoint": str(checkpoint)}, label=label)
        for name, label in (("iqn", "IQN"), ("ada-iqn", "Ada-IQN"), ("art-iqn", "ART-IQN"))
    ]
    results = evaluate(
        specs, load_protocol("zoo_configs/eval/maritime.yml", trials=20), workers=2, out=OUT / "eval", progress=False
    )
    write_report(results, OUT / "eval")
    (OUT / "run.json").write_text(
        json.dumps({"timesteps": TIMESTEPS, "joint_steps": venv.joint_steps, "train_seconds": round(train_s, 1)}, indent=2)
    )
    print(json.dumps({"train_seconds": train_s, "joint_steps": venv.joint_steps}))
