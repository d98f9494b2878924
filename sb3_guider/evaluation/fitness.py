"""Fitness functions: the paper's deployment fitness (Eq. 5) and a fast toy fitness for tests.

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

from guider_envs import ScenarioError, generate_scenario, resolve_world
from sb3_guider.evaluation import Condition, MethodSpec, Protocol, evaluate, register_method
from sb3_guider.evaluation.methods import RiskAdaptedModel
from sb3_guider.evaluation.seeds import EVOLUTION_SEEDS
from sb3_guider.evolution.ga import FitnessResult, program_hash
from sb3_guider.evolution.restricted import compile_program, random_situations
from sb3_guider.evolution.risk import FunctionRisk, load_validated
from sb3_guider.iqn import IQN

#: Seconds per decision of the worlds (10 x 0.05 s).
DECISION_SECONDS = 0.5


def make_evolved_iqn(checkpoint: str, source: str, device: str = "cpu") -> RiskAdaptedModel:
    """
    Factory ``iqn-evolved``: the IQN checkpoint acting on CVaR with an evolved program as its risk adapter.

    The program goes through :func:`~sb3_guider.evolution.risk.load_validated` (the deployment path).

    :param checkpoint: Path of the Phase-1 IQN checkpoint.
    :param source: The program text.
    :param device: Torch device.
    """
    return RiskAdaptedModel(IQN.load(checkpoint, device=device), load_validated(source))


register_method("iqn-evolved", make_evolved_iqn)


def paper_fitness(
    tsr: float, cr: float, act: float, weights: tuple[float, float, float] = (1.0, 2.0, 0.5), t_norm: float = 60.0
) -> float:
    """
    Eq. 5 of the paper.

    :param tsr: Team success rate in [0, 1].
    :param cr: Collision rate in [0, 1].
    :param act: Average completion time (s) of the robots that arrived.
    :param weights: ``(lambda_1, lambda_2, lambda_3)``.
    :param t_norm: Time normalisation (s).
    """
    return weights[0] * tsr - weights[1] * cr - weights[2] * act / t_norm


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
            if not math.isfinite(act):
                act = self.max_steps * DECISION_SECONDS
            metrics = {"tsr": tsr, "cr": cr, "act": act, "isr": summary["isr"].mean, "time_ms": summary["time_ms"].mean}
            scored.append(FitnessResult(paper_fitness(tsr, cr, act), metrics))
        return scored


class ToyFitness:
    """
    A fast, deterministic fitness for tests: closeness of a program's outputs to a target schedule.

    ``F = -mean |f(s) - target(s)|`` over fixed situations, with ``target = clip(min_clearance / scale, 0, 1)``.
    Programs run through the restricted compiler in-process (they have passed validation).

    :param scale: Clearance (m) at which the target reaches 1.
    :param n_situations: Fixed situations scored on.
    :param seed: Seed of the situations.
    """

    def __init__(self, scale: float = 4.0, n_situations: int = 60, seed: int = 7) -> None:
        self.scale = scale
        self.situations = random_situations(n_situations, seed)
        self.calls: list[int] = []  # batch sizes, so tests can see what was (re-)evaluated

    def describe(self) -> dict[str, Any]:
        """Settings that a resumed run must share."""
        return {"fitness": {"kind": "toy", "scale": self.scale, "n": len(self.situations)}}

    def __call__(self, sources: Sequence[str]) -> list[FitnessResult]:
        """Scores of a batch of programs."""
        self.calls.append(len(sources))
        results = []
        for source in sources:
            function = FunctionRisk(compile_program(source), min_alpha=1e-9).fn
            errors = []
            for s in self.situations:
                target = min(1.0, max(0.0, s.min_clearance / self.scale))
                errors.append(abs(float(function(s)) - target))
            results.append(FitnessResult(-sum(errors) / len(errors), {"mae": sum(errors) / len(errors)}))
        return results
