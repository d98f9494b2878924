"""
Why a checkpoint's robots time out in the evaluation: do they stop and stay stopped (the "standstill trap")?

Plays a checkpoint deterministically (as ``guider evaluate`` does) on one condition of a protocol and, for every robot
that timed out, looks at the decisions it made while standing still (speed 0): which actions, and how far apart the
nine action values were there. A greedy policy that ranks "brake" or "keep" first at speed 0 never moves again;
during training ε-greedy exploration kicks such robots loose, so the training success rate does not show it.

    python reports/paper/standstill.py --algo ieqn --checkpoint RUN/terrestrial/train/ieqn_s0/final_model.zip \
        --protocol zoo_configs/eval/terrestrial.yml --condition robots=3 --trials 20

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch as th

from sb3_guider.evaluation.methods import make_ieqn, make_iqn
from sb3_guider.evaluation.protocol import load_protocol
from sb3_guider.evaluation.runner import make_world


def main() -> None:
    """Parse the arguments, play the trials, print the JSON summary."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[1])
    parser.add_argument("--algo", choices=("iqn", "ieqn"), required=True)
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--protocol", required=True)
    parser.add_argument("--condition", required=True, help="condition name, e.g. robots=3")
    parser.add_argument("--trials", type=int, default=20, help="episodes: the condition's first scenario seeds")
    args = parser.parse_args()

    protocol = load_protocol(args.protocol, trials=args.trials)
    by_name = {condition.name: condition for condition in protocol.conditions}
    if args.condition not in by_name:
        parser.error(f"no condition {args.condition!r} in {args.protocol}; it has {sorted(by_name)}")
    condition = by_name[args.condition]
    method = (make_ieqn if args.algo == "ieqn" else make_iqn)(args.checkpoint)
    policy = method.model.policy

    robots = timeouts = 0
    standstill_actions = np.zeros(policy.action_space.n, dtype=np.int64)
    timed_out_standing = 0  # timed-out robots that were at speed 0 for their last decision
    value_spreads: list[float] = []  # max - min action value at standstill decisions of timed-out robots
    for seed in condition.seeds:
        world = make_world(protocol.world, protocol.rewards, condition)
        world.reset_worlds([0], seeds=[int(seed)])
        method.reset(np.ones(world.n_robots, dtype=bool))
        observations = world.observe()[0]
        standing: list[tuple[int, int, float]] = []  # (robot, action, value spread) at speed 0
        last_speed = np.zeros(world.n_robots)
        while world.active[0].any():
            active = world.active[0].copy()
            actions, _ = method.predict(observations, None, None, True)
            with th.no_grad():
                values = policy.q_values(
                    policy.obs_to_tensor(observations)[0], deterministic=True
                ).numpy()  # (robots, n_actions)
            for robot in np.flatnonzero(active & (world.speeds[0] == 0.0)):
                standing.append((int(robot), int(actions[robot]), float(np.ptp(values[robot]))))
            last_speed = np.where(active, world.speeds[0], last_speed)
            observations = world.step(np.asarray(actions, dtype=np.int64).reshape(1, -1)).observations[0]
        timed_out = ~(world.reached[0] | world.collided[0])
        robots += world.n_robots
        timeouts += int(timed_out.sum())
        timed_out_standing += int((timed_out & (last_speed == 0.0)).sum())
        for robot, action, spread in standing:
            if timed_out[robot]:
                standstill_actions[action] += 1
                value_spreads.append(spread)
    print(json.dumps({
        "checkpoint": args.checkpoint,
        "condition": args.condition,
        "trials": condition.trials,
        "robots": robots,
        "timeout_rate": timeouts / robots,
        "timed_out_robots_standing_at_the_end": timed_out_standing,
        "standstill_decisions_of_timed_out_robots": int(standstill_actions.sum()),
        "their_actions": standstill_actions.tolist(),
        "their_action_value_spread_median": float(np.median(value_spreads)) if value_spreads else None,
    }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
