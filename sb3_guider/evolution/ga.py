"""The genetic algorithm of GUIDER's risk-function search, checkpointed after every generation.

Per generation: the ``elites`` best individuals are carried over; every other slot gets a parent by tournament,
then with probability ``crossover_p`` a crossover with a second tournament winner and, independently, with
probability ``mutation_p`` a mutation (with an instruction drawn from ``instructions``); a slot where neither
applies copies its parent. Every new program passes :func:`~sb3_guider.evolution.validation.validate_program`;
a rejected one is recorded as discarded and the slot tries again (``max_attempts`` times, then it copies its parent).
Generation 0 is the operator's seed programs.

All randomness comes from ``numpy.random.default_rng([seed, generation])``, so with a deterministic operator and
fitness a run is reproducible and a resumed run continues exactly as an uninterrupted one. Files under ``out``:

- ``config.json``: the configuration (a resume with different settings, other than ``generations``, is refused);
- ``scores.jsonl``: every program scored so far (by SHA-256 of its text), appended as batches finish, so a run
  killed in the middle of a generation re-evaluates nothing already scored;
- ``generations.jsonl``: one line per finished generation: every program of the population and every discarded
  one, with its fitness, validation verdict, parents and the operator's record.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from sb3_guider.evolution.operators import DEFAULT_INSTRUCTIONS, Operator, OperatorResult, Parent
from sb3_guider.evolution.validation import CachedValidator, ValidationResult

CONFIG_FILE = "config.json"
SCORES_FILE = "scores.jsonl"
GENERATIONS_FILE = "generations.jsonl"


@dataclass(frozen=True)
class EvolutionConfig:
    """
    Hyper-parameters of the search (defaults: the paper's).

    :param population: ``N_p``.
    :param generations: ``G_max`` (generation 0, the seeds, included).
    :param elites: ``N_e``.
    :param crossover_p: ``p_c``.
    :param mutation_p: ``p_m``.
    :param tournament: ``T_s``.
    :param seed: Seed of every random choice of the GA (and of the program operator's edits).
    :param max_attempts: New programs a slot tries before it copies its parent.
    :param instructions: Instructions of semantic mutations.
    """

    population: int = 10
    generations: int = 10
    elites: int = 1
    crossover_p: float = 0.7
    mutation_p: float = 0.2
    tournament: int = 2
    seed: int = 0
    max_attempts: int = 5
    instructions: tuple[str, ...] = DEFAULT_INSTRUCTIONS

    def __post_init__(self) -> None:
        for name in ("population", "generations", "tournament", "max_attempts"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if not 0 <= self.elites < self.population:
            raise ValueError(f"elites must lie in [0, population), got {self.elites}")
        if self.tournament > self.population:
            raise ValueError(f"tournament ({self.tournament}) cannot exceed the population ({self.population})")
        for name in ("crossover_p", "mutation_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be a probability, got {getattr(self, name)!r}")
        if not self.instructions:
            raise ValueError("give at least one mutation instruction")

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        data = asdict(self)
        data["instructions"] = list(self.instructions)
        return data


@dataclass(frozen=True)
class FitnessResult:
    """
    The score of one program.

    :param fitness: Scalar fitness (higher is better).
    :param metrics: What it was computed from (TSR, CR, ACT, ...).
    :param episodes: Per-episode scores, in the fitness's fixed episode order (paired comparisons), if it has them.
    :param source: The program that earned the score when the fitness changed it (constants tuned); the GA then
        puts it in the candidate's place. ``None``: the program as given.
    """

    fitness: float
    metrics: dict[str, float] = field(default_factory=dict)
    episodes: tuple[float, ...] = ()
    source: str | None = None


class FitnessFunction(Protocol):
    """Scores a batch of validated programs (a batch lets an implementation run them in parallel)."""

    def __call__(self, sources: Sequence[str]) -> list[FitnessResult]:
        """One result per program, in order."""
        ...


@dataclass(frozen=True)
class Individual:
    """
    A program of a generation (kept or discarded).

    :param id: ``g<generation>-<slot>`` for members, ``g<generation>-x<k>`` for discarded programs.
    :param source: The program.
    :param generation: Generation it was made in.
    :param origin: ``seed``, ``elite``, ``copy``, ``crossover``, ``mutation`` or ``crossover+mutation``.
    :param parents: Ids of its parents.
    :param validation: Verdict of the gate (``None`` for elites and copies: their text was validated before).
    :param fitness: Its fitness (``None`` if discarded).
    :param metrics: Metrics behind the fitness.
    :param detail: The operators' records (kinds of edits, instructions, failures).
    """

    id: str
    source: str
    generation: int
    origin: str
    parents: tuple[str, ...] = ()
    validation: ValidationResult | None = None
    fitness: float | None = None
    metrics: dict[str, float] = field(default_factory=dict)
    detail: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        data = asdict(self)
        data["parents"] = list(self.parents)
        data["validation"] = None if self.validation is None else self.validation.to_dict()
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Individual:
        """
        Inverse of :meth:`to_dict`.

        :param data: A dict written by :meth:`to_dict`.
        """
        validation = data.get("validation")
        return cls(
            **{
                **data,
                "parents": tuple(data.get("parents", ())),
                "validation": None if validation is None else ValidationResult.from_dict(validation),
            }
        )


@dataclass(frozen=True)
class Generation:
    """
    A finished generation.

    :param index: Generation number.
    :param population: Its members, in slot order, scored.
    :param discarded: Programs the gate rejected while it was built.
    :param failures: Operator calls that produced no program (reason and detail).
    """

    index: int
    population: tuple[Individual, ...]
    discarded: tuple[Individual, ...] = ()
    failures: tuple[dict[str, Any], ...] = ()

    @property
    def best(self) -> Individual:
        """The fittest member (the earliest slot on ties)."""
        return max(self.population, key=lambda i: (_fitness(i), -self.population.index(i)))

    def to_dict(self) -> dict[str, Any]:
        """JSON form (one line of ``generations.jsonl``)."""
        fitness = [_fitness(i) for i in self.population]
        return {
            "generation": self.index,
            "best": self.best.id,
            "fitness": {"best": max(fitness), "mean": float(np.mean(fitness)), "worst": min(fitness)},
            "population": [i.to_dict() for i in self.population],
            "discarded": [i.to_dict() for i in self.discarded],
            "failures": list(self.failures),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Generation:
        """
        Inverse of :meth:`to_dict`.

        :param data: A line of ``generations.jsonl``.
        """
        return cls(
            index=int(data["generation"]),
            population=tuple(Individual.from_dict(i) for i in data["population"]),
            discarded=tuple(Individual.from_dict(i) for i in data["discarded"]),
            failures=tuple(data.get("failures", ())),
        )


def _fitness(individual: Individual) -> float:
    return -math.inf if individual.fitness is None else individual.fitness


def program_hash(source: str) -> str:
    """SHA-256 of a program's text (the key of the score cache)."""
    return hashlib.sha256(source.encode()).hexdigest()


@dataclass
class EvolutionResult:
    """
    A finished (or resumed-and-finished) search.

    :param config: Its configuration.
    :param generations: Every generation, in order.
    """

    config: EvolutionConfig
    generations: list[Generation]

    @property
    def best(self) -> Individual:
        """The fittest program of the whole run (the earliest on ties)."""
        members = [i for g in self.generations for i in g.population]
        return max(members, key=lambda i: (_fitness(i), -members.index(i)))

    def fitness_per_generation(self) -> list[dict[str, float]]:
        """Best, mean and worst fitness of every generation."""
        return [Generation.to_dict(g)["fitness"] for g in self.generations]

    def discarded_share(self) -> float:
        """Share of newly generated programs the gate rejected (the paper reports 3.5 %)."""
        discarded = sum(len(g.discarded) for g in self.generations)
        accepted = sum(1 for g in self.generations for i in g.population if i.validation is not None)
        total = discarded + accepted
        return discarded / total if total else 0.0

    def lineage(self, individual: Individual | None = None) -> list[dict[str, Any]]:
        """
        The ancestry of an individual (default: the best), newest first, each ancestor once.

        :param individual: Whose ancestry.
        """
        by_id = {i.id: i for g in self.generations for i in (*g.population, *g.discarded)}
        start = individual or self.best
        order, queue, seen = [], [start.id], set()
        while queue:
            current = by_id.get(queue.pop(0))
            if current is None or current.id in seen:
                continue
            seen.add(current.id)
            order.append(
                {
                    "id": current.id,
                    "generation": current.generation,
                    "origin": current.origin,
                    "parents": list(current.parents),
                    "fitness": current.fitness,
                    "detail": current.detail,
                }
            )
            queue.extend(current.parents)
        return order


class _Checkpoint:
    def __init__(self, out: str | os.PathLike[str] | None, header: dict[str, Any]) -> None:
        self.out = None if out is None else Path(out)
        self.scores: dict[str, FitnessResult] = {}
        self.generations: list[Generation] = []
        if self.out is None:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        config_path = self.out / CONFIG_FILE
        if config_path.exists():
            previous = json.loads(config_path.read_text())
            strip = lambda h: {**h, "config": {k: v for k, v in h["config"].items() if k != "generations"}}  # noqa: E731
            if strip(previous) != strip(header):
                raise ValueError(f"{self.out} holds a run with other settings: {previous} (now {header}); use another --out")
        config_path.write_text(json.dumps(header, indent=2))
        for line in self._lines(SCORES_FILE):
            result = FitnessResult(line["fitness"], line["metrics"], tuple(line.get("episodes", ())), line.get("source"))
            self.scores[line["hash"]] = result
            if result.source is not None:
                self.scores.setdefault(program_hash(result.source), replace(result, source=None))
        for line in self._lines(GENERATIONS_FILE):
            if line["generation"] == len(self.generations):
                self.generations.append(Generation.from_dict(line))

    def _lines(self, name: str) -> list[dict[str, Any]]:
        assert self.out is not None
        path = self.out / name
        if not path.exists():
            return []
        lines = []
        for text in path.read_text().splitlines():
            try:
                lines.append(json.loads(text))
            except json.JSONDecodeError:
                continue  # a line cut by a kill: its content is produced again
        return lines

    def _append(self, name: str, entry: dict[str, Any]) -> None:
        if self.out is None:
            return
        path = self.out / name
        broken = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
        with path.open("a") as handle:
            handle.write(("\n" if broken else "") + json.dumps(entry) + "\n")
            handle.flush()
            os.fsync(handle.fileno())

    def add_scores(self, sources: Sequence[str], results: Sequence[FitnessResult]) -> None:
        for source, result in zip(sources, results, strict=True):
            key = program_hash(source)
            self.scores[key] = result
            if result.source is not None:
                self.scores.setdefault(program_hash(result.source), replace(result, source=None))
            entry: dict[str, Any] = {"hash": key, "fitness": result.fitness, "metrics": result.metrics}
            if result.episodes:
                entry["episodes"] = list(result.episodes)
            if result.source is not None:
                entry["source"] = result.source
            self._append(SCORES_FILE, entry)

    def add_generation(self, generation: Generation) -> None:
        self.generations.append(generation)
        self._append(GENERATIONS_FILE, generation.to_dict())


class _Breeder:
    """Builds one generation's members (unscored) and its discarded programs."""

    def __init__(self, config: EvolutionConfig, operator: Operator, validator: Callable[[str], ValidationResult]) -> None:
        self.config = config
        self.operator = operator
        self.validator = validator

    def initial(self, rng: np.random.Generator) -> tuple[list[Individual], list[Individual], list[dict[str, Any]]]:
        members: list[Individual] = []
        discarded: list[Individual] = []
        failures: list[dict[str, Any]] = []
        results = list(self.operator.seed(self.config.population, rng))
        budget = self.config.population * self.config.max_attempts
        while len(members) < self.config.population and budget > 0:
            if not results:
                if not members:
                    break
                parent = members[int(rng.integers(len(members)))]
                results = [self.operator.mutate(Parent(parent.source), rng, self._instruction(rng))]
            result = results.pop(0)
            budget -= 1
            self._judge(result, 0, "seed", (), members, discarded, failures)
        if not members:
            raise RuntimeError(f"no seed program passed validation; failures: {failures}, discarded: {len(discarded)}")
        while len(members) < self.config.population:  # too few valid seeds: repeat the valid ones
            source = members[len(members) % len(members)]
            members.append(replace(source, id=f"g0-{len(members)}", origin="copy", parents=(source.id,), validation=None))
        return members, discarded, failures

    def _instruction(self, rng: np.random.Generator) -> str:
        return str(self.config.instructions[int(rng.integers(len(self.config.instructions)))])

    def _judge(
        self,
        result: OperatorResult,
        generation: int,
        origin: str,
        parents: tuple[str, ...],
        members: list[Individual],
        discarded: list[Individual],
        failures: list[dict[str, Any]],
    ) -> bool:
        if result.source is None:
            failures.append({"origin": origin, "parents": list(parents), "error": result.error, "detail": result.detail})
            return False
        verdict = self.validator(result.source)
        if verdict.ok:
            ident = f"g{generation}-{len(members)}"
            members.append(Individual(ident, result.source, generation, origin, parents, verdict, detail=result.detail))
            return True
        ident = f"g{generation}-x{len(discarded)}"
        discarded.append(Individual(ident, result.source, generation, origin, parents, verdict, detail=result.detail))
        return False

    def _tournament(self, population: Sequence[Individual], rng: np.random.Generator) -> Individual:
        picks = rng.choice(len(population), size=self.config.tournament, replace=False)
        return population[min(picks, key=lambda k: (-_fitness(population[k]), k))]

    def next(
        self, population: Sequence[Individual], generation: int, rng: np.random.Generator
    ) -> tuple[list[Individual], list[Individual], list[dict[str, Any]]]:
        config = self.config
        ranked = sorted(range(len(population)), key=lambda k: (-_fitness(population[k]), k))
        members: list[Individual] = []
        for k in ranked[: config.elites]:
            elite = population[k]
            members.append(_carry(elite, f"g{generation}-{len(members)}", generation, "elite", {}))
        discarded: list[Individual] = []
        failures: list[dict[str, Any]] = []
        while len(members) < config.population:
            placed = False
            for _ in range(config.max_attempts):
                first = self._tournament(population, rng)
                parents: tuple[str, ...] = (first.id,)
                result = OperatorResult(first.source)
                kinds = []
                if rng.random() < config.crossover_p:
                    second = self._tournament(population, rng)
                    parents = (first.id, second.id)
                    result = self.operator.crossover(_parent(first), _parent(second), rng)
                    kinds.append("crossover")
                if result.source is not None and rng.random() < config.mutation_p:
                    base = result
                    result = self.operator.mutate(Parent(base.source or "", _summary(first)), rng, self._instruction(rng))
                    steps = [d["kind"] for d in (base.detail, result.detail) if "kind" in d]
                    result = replace(result, detail={**base.detail, **result.detail, "kind": " then ".join(steps)})
                    kinds.append("mutation")
                if not kinds:
                    copy = _carry(first, f"g{generation}-{len(members)}", generation, "copy", {})
                    members.append(copy)
                    placed = True
                    break
                if self._judge(result, generation, "+".join(kinds), parents, members, discarded, failures):
                    placed = True
                    break
            if not placed:  # every attempt failed: keep the slot filled with the last tournament winner
                copy = _carry(
                    first, f"g{generation}-{len(members)}", generation, "copy", {"after_failed_attempts": config.max_attempts}
                )
                members.append(copy)
        return members, discarded, failures


def _carry(individual: Individual, ident: str, generation: int, origin: str, detail: dict[str, Any]) -> Individual:
    # An elite or a copy: same program (so same score), new id, the old one as its parent, no new verdict.
    return replace(
        individual, id=ident, generation=generation, origin=origin, parents=(individual.id,), validation=None, detail=detail
    )


def _summary(individual: Individual) -> dict[str, Any]:
    return {"fitness": individual.fitness, **individual.metrics}


def _parent(individual: Individual) -> Parent:
    return Parent(individual.source, _summary(individual))


def run_evolution(
    config: EvolutionConfig,
    operator: Operator,
    fitness: FitnessFunction,
    out: str | os.PathLike[str] | None = None,
    validator: Callable[[str], ValidationResult] | None = None,
    description: dict[str, Any] | None = None,
    progress: Callable[[Generation], None] | None = None,
    score_batch: int | None = None,
) -> EvolutionResult:
    """
    Run (or resume) the search.

    :param config: Hyper-parameters and seed.
    :param operator: Variation operator (:class:`~sb3_guider.evolution.operators.ProgramOperator` or
        :class:`~sb3_guider.evolution.llm.LLMOperator`).
    :param fitness: Scores batches of validated programs (deterministic for a reproducible run).
    :param out: Checkpoint directory; finished generations found there are not run again and programs already
        scored are not scored again. ``None`` keeps everything in memory.
    :param validator: The gate (default: a :class:`~sb3_guider.evolution.validation.CachedValidator` with
        default limits).
    :param description: Extra settings that must match on resume (fitness settings, operator), stored in
        ``config.json``.
    :param progress: Called with every finished generation.
    :param score_batch: Programs per fitness call (each batch is checkpointed when it returns); ``None``: the whole
        generation's new programs in one call. ``1`` checkpoints after every candidate (a long fitness).
    :return: All generations.
    """
    header = {
        "config": config.to_dict(),
        "operator": getattr(operator, "name", type(operator).__name__),
        **(description or {}),
    }
    checkpoint = _Checkpoint(out, header)
    breeder = _Breeder(config, operator, validator or CachedValidator())
    for index in range(len(checkpoint.generations), config.generations):
        rng = np.random.default_rng([config.seed, index])
        if index == 0:
            members, discarded, failures = breeder.initial(rng)
        else:
            members, discarded, failures = breeder.next(checkpoint.generations[-1].population, index, rng)
        missing = list(dict.fromkeys(m.source for m in members if program_hash(m.source) not in checkpoint.scores))
        for start in range(0, len(missing), score_batch or len(missing) or 1):
            batch = missing[start : start + (score_batch or len(missing))]
            checkpoint.add_scores(batch, fitness(batch))  # a kill loses at most the batch being scored
        scored = []
        for member in members:
            score = checkpoint.scores[program_hash(member.source)]
            if score.source is not None:  # the fitness tuned the program: the tuned one takes the slot
                detail = {**member.detail, "tuned_from": program_hash(member.source)[:16]}
                member = replace(member, source=score.source, detail=detail)
            scored.append(replace(member, fitness=float(score.fitness), metrics=dict(score.metrics)))
        generation = Generation(index, tuple(scored), tuple(discarded), tuple(failures))
        checkpoint.add_generation(generation)
        if progress is not None:
            progress(generation)
    return EvolutionResult(config, checkpoint.generations[: config.generations])
