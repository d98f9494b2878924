"""Per-episode records and the paper's metrics (``reference_lin_stack.md`` §2.3).

Per condition, pooled over all its episodes:

- **TSR**: fraction of episodes in which every robot reached its goal;
- **ISR**: robots that reached their goal / all robots;
- **CR**: robots that collided / all robots (a robot counts once; arriving and colliding in one step is a collision);
- **timeout**: robots neither arrived nor collided at the step cap / all robots;
- **ACT** (s): mean over the robots that reached their goal of ``decision_period x active steps``;
- **EC**: mean over the same robots of ``sum |a|/0.4 + |w|/(pi/6)`` over their active steps;
- **path** (m): mean path length of the same robots;
- **Time** (ms): wall time of the method's ``predict`` calls divided by the robot decisions they made.

ACT, EC and path are NaN when no robot of the pool succeeded.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Metric names in table order, with the direction that is better.
METRICS: tuple[str, ...] = ("tsr", "isr", "cr", "act", "ec", "time_ms", "timeout", "path")
HIGHER_IS_BETTER: dict[str, bool] = {
    "tsr": True,
    "isr": True,
    "cr": False,
    "act": False,
    "ec": False,
    "time_ms": False,
    "timeout": False,
    "path": False,
}
#: Metrics shown as percentages.
PERCENT_METRICS = frozenset({"tsr", "isr", "cr", "timeout"})
#: Metrics that do not depend on the machine (all but the timing).
DETERMINISTIC_METRICS: tuple[str, ...] = tuple(m for m in METRICS if m != "time_ms")


@dataclass(frozen=True)
class EpisodeRecord:
    """
    The outcome of one episode of one method, per robot where it is a tuple.

    :param method: Key of the method spec (:attr:`MethodSpec.key`).
    :param label: Label of the method (rows of the tables).
    :param method_seed: Training seed of the method instance, if any.
    :param condition: Condition name.
    :param trial: Trial index in the condition.
    :param scenario_seed: The scenario seed.
    :param steps: World steps until no robot was active (or the cap).
    :param success: Robot reached its goal without colliding.
    :param collided: Robot collided (with an obstacle or a robot).
    :param timeout: Robot was still under way at the step cap.
    :param times: Active time of each robot (s): decision period x active steps.
    :param energies: Control effort of each robot over its active steps.
    :param path_lengths: Distance travelled by each robot (m).
    :param mean_return: Mean undiscounted return over the robots.
    :param predict_seconds: Total wall time inside ``predict`` (s).
    :param decisions: Robot decisions made by those calls (rows passed to ``predict``).
    """

    method: str
    label: str
    method_seed: int | None
    condition: str
    trial: int
    scenario_seed: int
    steps: int
    success: tuple[bool, ...]
    collided: tuple[bool, ...]
    timeout: tuple[bool, ...]
    times: tuple[float, ...]
    energies: tuple[float, ...]
    path_lengths: tuple[float, ...]
    mean_return: float
    predict_seconds: float
    decisions: int

    @property
    def robots(self) -> int:
        """Robots in the episode."""
        return len(self.success)

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> EpisodeRecord:
        """
        Inverse of :meth:`to_dict`.

        :param data: A dict as written by :meth:`to_dict`.
        """
        tuples = {"success", "collided", "timeout", "times", "energies", "path_lengths"}
        fields: dict[str, Any] = {k: tuple(v) if k in tuples else v for k, v in data.items()}
        return cls(**fields)


def condition_metrics(episodes: Sequence[EpisodeRecord]) -> dict[str, float]:
    """
    The metrics of a pool of episodes (one method instance, one condition or the whole protocol).

    :param episodes: The pool; must not be empty.
    :return: ``{metric: value}`` for :data:`METRICS`, plus ``episodes`` and ``robots``.
    """
    if not episodes:
        raise ValueError("no episodes to aggregate")
    # Sort so that the floating-point sums do not depend on the order in which workers finished.
    episodes = sorted(episodes, key=lambda e: (e.condition, e.trial))
    success = np.concatenate([np.asarray(e.success, dtype=bool) for e in episodes])
    collided = np.concatenate([np.asarray(e.collided, dtype=bool) for e in episodes])
    timeout = np.concatenate([np.asarray(e.timeout, dtype=bool) for e in episodes])
    times = np.concatenate([np.asarray(e.times, dtype=float) for e in episodes])
    energies = np.concatenate([np.asarray(e.energies, dtype=float) for e in episodes])
    paths = np.concatenate([np.asarray(e.path_lengths, dtype=float) for e in episodes])
    decisions = sum(e.decisions for e in episodes)
    seconds = math.fsum(e.predict_seconds for e in episodes)
    return {
        "tsr": float(np.mean([all(e.success) for e in episodes])),
        "isr": float(success.mean()),
        "cr": float(collided.mean()),
        "timeout": float(timeout.mean()),
        "act": float(times[success].mean()) if success.any() else math.nan,
        "ec": float(energies[success].mean()) if success.any() else math.nan,
        "path": float(paths[success].mean()) if success.any() else math.nan,
        "time_ms": 1000.0 * seconds / decisions if decisions else math.nan,
        "episodes": float(len(episodes)),
        "robots": float(success.size),
    }


@dataclass(frozen=True)
class Summary:
    """
    A metric across method instances (e.g. training seeds): mean, sample SD (0 for one instance) and count.

    :param mean: Mean over the instances with a finite value (NaN if none).
    :param sd: Sample standard deviation (``ddof=1``) over them, 0 with one instance.
    :param n: Instances with a finite value.
    """

    mean: float
    sd: float
    n: int


def summarise(values: Iterable[float]) -> Summary:
    """
    Mean ± SD of per-instance values, ignoring NaN.

    :param values: One value per method instance.
    """
    finite = np.asarray([v for v in values if math.isfinite(v)], dtype=float)
    if finite.size == 0:
        return Summary(math.nan, math.nan, 0)
    sd = float(finite.std(ddof=1)) if finite.size > 1 else 0.0
    return Summary(float(finite.mean()), sd, int(finite.size))


def paper_fitness(
    tsr: float,
    cr: float,
    act: float,
    cap_seconds: float | None = None,
    weights: tuple[float, float, float] = (1.0, 2.0, 0.5),
    t_norm: float = 60.0,
) -> float:
    """
    Eq. 5 of the paper, ``F = lambda_1 TSR - lambda_2 CR - lambda_3 ACT / t_norm``: the deployment fitness of the
    risk-function search, of the Optuna studies and of the training-time evaluation.

    :param tsr: Team success rate in [0, 1].
    :param cr: Collision rate in [0, 1].
    :param act: Average completion time (s) of the robots that arrived; NaN when none did.
    :param cap_seconds: The ACT used when ``act`` is NaN (no robot arrived): the step cap's duration, the worst case,
        so that a pool without arrivals is not rewarded for it. ``None``: a NaN ACT gives a NaN fitness.
    :param weights: ``(lambda_1, lambda_2, lambda_3)``.
    :param t_norm: Time normalisation (s).
    """
    if cap_seconds is not None and not math.isfinite(act):
        act = cap_seconds
    return weights[0] * tsr - weights[1] * cr - weights[2] * act / t_norm
