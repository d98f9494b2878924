"""Shared pieces of the evaluation tests: a tiny protocol and module-level (picklable) test methods."""

import numpy as np

from sb3_guider.evaluation import protocol_from_dict

CALLS: list[dict] = []  # factory calls made in this process (in-process runs only)


def tiny_protocol_dict(**changes):
    data = {
        "name": "tiny",
        "world": "maritime",
        "defaults": {"obstacles": 2, "vortices": 2, "min_start_goal": 30.0, "max_steps": 40, "trials": 3},
        "conditions": [{"robots": 2, "seeds": [2_950_000, 2_950_100]}, {"robots": 3, "seeds": [2_951_000, 2_951_100]}],
    }
    data.update(changes)
    return data


def tiny_protocol(**changes):
    return protocol_from_dict(tiny_protocol_dict(**changes), source="tiny.yml")


class ConstantAction:
    """Always the same action; stateless."""

    def __init__(self, action: int = 7) -> None:
        self.action = action

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.full(len(observation), self.action, dtype=np.int64), state


class StatefulRecorder(ConstantAction):
    """Has ``reset``: the harness must call it per episode and pass every robot's row."""

    def __init__(self, action: int = 7) -> None:
        super().__init__(action)
        self.resets: list[np.ndarray] = []
        self.batch_sizes: list[int] = []

    def reset(self, slot_mask):
        self.resets.append(np.asarray(slot_mask).copy())

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.batch_sizes.append(len(observation))
        return super().predict(observation, state, episode_start, deterministic)


def counting_iapf(**kwargs):
    from sb3_guider.baselines import IAPFController

    CALLS.append(dict(kwargs))
    return IAPFController(**kwargs)


def noted_iapf(notes: str, **kwargs):
    """IAPF with a file argument (stands for a checkpoint: the resume key must follow its content)."""
    return counting_iapf(**kwargs)


def dying_method(**kwargs):
    """Kills the worker process that builds it (stands for a worker killed or out of memory)."""
    import os

    os._exit(3)
