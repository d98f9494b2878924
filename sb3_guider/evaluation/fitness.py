"""The deployment fitness of the paper's risk-function evolution (Eq. 5, :func:`~sb3_guider.evaluation.metrics.paper_fitness`).

Eq. 5: ``F = 1.0 TSR - 2.0 CR - 0.5 ACT / 60``, measured by deploying one fixed Phase-1 IQN checkpoint with the
candidate as its risk adapter on the held-out highest-density scenario (12 robots, 4 obstacles, 6 vortices in the
Maritime world, none in the Terrestrial one; start-goal at least 40 m; cap 360 steps), on the same scenario seeds for
every candidate, taken from :data:`~sb3_guider.evaluation.seeds.EVOLUTION_SEEDS` (disjoint from every test
protocol). When no robot arrives, ACT is undefined; it is then taken as the step cap's duration (the worst case), so
such a candidate is not rewarded for it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from guider_envs import WORLD_PHYSICS, ScenarioError, generate_scenario, resolve_world
from sb3_guider.evaluation.methods import MethodSpec
from sb3_guider.evaluation.metrics import paper_fitness
from sb3_guider.evaluation.protocol import Condition, Protocol
from sb3_guider.evaluation.runner import evaluate
from sb3_guider.evaluation.seeds import EVOLUTION_SEEDS
from sb3_guider.evolution.ga import FitnessResult, program_hash


def fitness_protocol(
    world: str = "maritime", trials: int = 10, max_steps: int = 360, first_seed: int = EVOLUTION_SEEDS.start
) -> Protocol:
    """
    The held-out highest-density scenario on evolution seeds.

    Built directly rather than with ``protocol_from_dict``, which refuses evolution seeds for test protocols.

    :param world: ``"maritime"`` (6 vortices) or ``"terrestrial"`` (none).
    :param trials: Episodes per candidate (seeds ``first_seed .. first_seed + trials - 1``).
    :param max_steps: Step cap.
    :param first_seed: First scenario seed (inside ``EVOLUTION_SEEDS``).
    """
    if world not in ("maritime", "terrestrial"):
        raise ValueError(f"world must be 'maritime' or 'terrestrial', got {world!r}")
    seeds = range(first_seed, first_seed + trials)
    if trials < 1 or seeds.start < EVOLUTION_SEEDS.start or seeds.stop > EVOLUTION_SEEDS.stop:
        raise ValueError(f"fitness seeds {seeds} must be a non-empty range inside EVOLUTION_SEEDS {EVOLUTION_SEEDS}")
    condition = Condition(
        name="fitness",
        robots=12,
        obstacles=4,
        vortices=6 if world == "maritime" else 0,
        min_start_goal=40.0,
        max_steps=max_steps,
        trials=trials,
        seed_start=seeds.start,
        seed_stop=seeds.stop,
    )
    protocol = Protocol(name=f"evolution-{world}", world=world, conditions=(condition,))
    scenario, physics, _ = resolve_world(world, condition.scenario_config())
    try:
        generate_scenario(scenario, physics, seeds.start)
    except ScenarioError as error:
        raise ValueError(f"the fitness scenario cannot be generated: {error}") from error
    return protocol


class DeploymentFitness:
    """
    Eq. 5 by deployment: every candidate of a batch runs on the fitness protocol in parallel worker processes.

    :param checkpoint: The fixed Phase-1 IQN checkpoint.
    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param trials: Episodes per candidate.
    :param workers: Worker processes of the evaluation harness.
    :param max_steps: Step cap of an episode.
    :param first_seed: First scenario seed.
    :param device: Torch device of the workers.
    """

    def __init__(
        self,
        checkpoint: str,
        world: str = "maritime",
        trials: int = 10,
        workers: int = 1,
        max_steps: int = 360,
        first_seed: int = EVOLUTION_SEEDS.start,
        device: str = "cpu",
    ) -> None:
        self.checkpoint = str(checkpoint)
        self.protocol = fitness_protocol(world, trials, max_steps, first_seed)
        self.workers = workers
        self.device = device
        self.max_steps = max_steps
        self.cap_seconds = max_steps * WORLD_PHYSICS[world].decision_period  # the ACT of a pool without arrivals

    def describe(self) -> dict[str, Any]:
        """Settings that a resumed run must share."""
        condition = self.protocol.conditions[0]
        fitness = {
            "kind": "deployment",
            "checkpoint": self.checkpoint,
            "protocol": self.protocol.name,
            "condition": condition.fingerprint(),
            "seeds": [condition.seed_start, condition.seed_stop],
        }
        return {"fitness": fitness}

    def __call__(self, sources: Sequence[str]) -> list[FitnessResult]:
        """Scores of a batch of programs."""
        labels = [program_hash(s)[:16] for s in sources]
        specs = [
            MethodSpec("iqn-evolved", {"checkpoint": self.checkpoint, "source": s, "device": self.device}, label=label)
            for s, label in zip(sources, labels, strict=True)
        ]
        results = evaluate(specs, self.protocol, workers=self.workers, progress=False)
        scored = []
        for label in labels:
            summary = results.summary(label)
            tsr, cr, act = summary["tsr"].mean, summary["cr"].mean, summary["act"].mean
            fitness = paper_fitness(tsr, cr, act, cap_seconds=self.cap_seconds)
            act = act if math.isfinite(act) else self.cap_seconds
            metrics = {"tsr": tsr, "cr": cr, "act": act, "isr": summary["isr"].mean, "time_ms": summary["time_ms"].mean}
            scored.append(FitnessResult(fitness, metrics))
        return scored
