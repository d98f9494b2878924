"""A low-noise search for risk functions (issue 25): the test's mix of conditions, common random numbers, several
Phase-1 checkpoints, constants tuned by Optuna per candidate, behaviour-identical programs scored once, and the
finalists re-scored on fresh scenarios before a winner is named.

Pieces, each usable alone:

- :class:`ScenarioSet`: the conditions of a world's test protocol (3-12 robots, 6 obstacles, 6 vortices on Maritime,
  none on Terrestrial, 40 m, 360 steps) with seeds from a block of :data:`~sb3_guider.evaluation.seeds.EVOLUTION_SEEDS`
  (disjoint from every test protocol); ``search`` and ``heldout`` blocks never overlap.
- :class:`EpisodeRunner`: plays a risk adapter on every (checkpoint, condition, seed) of a set, in-process, one
  model per checkpoint loaded once; returns per-episode Eq. 5 scores in a fixed order, so two candidates' vectors are
  paired episode by episode (common random numbers).
- :func:`behaviour_signature`: a program's α on a fixed battery of situations; equal signatures are scored once.
- :class:`ConstantTuner`: a candidate's numeric constants tuned by Optuna (TPE, seeded; the original values are
  the first trial) on the search scenarios, within a trial budget per candidate.
- :class:`MixFitness`: the GA's fitness from the three (scores one candidate at a time, so the GA checkpoints after
  each); the tuned program is handed back in :attr:`FitnessResult.source` and replaces the candidate.
- :func:`rescore_finalists`: the held-out re-score, each finalist paired with the reference rule
  (:func:`~sb3_guider.evaluation.paired.paired_bootstrap`).

The score of an episode is Eq. 5 on that episode (``TSR_i - 2 CR_i - 0.5 ACT_i / 60``, ``TSR_i`` 1 when every robot
arrived, ``ACT_i`` the mean time of the robots that arrived or the step cap's duration when none did); a candidate's
fitness is their mean and its standard error ``sd / sqrt(n)`` is reported with it.
"""

from __future__ import annotations

import ast
import hashlib
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from sb3_guider.evaluation.paired import paired_bootstrap
from sb3_guider.evaluation.seeds import EVALUATION_SEEDS, EVOLUTION_SEEDS
from sb3_guider.evolution.ga import FitnessResult, program_hash
from sb3_guider.evolution.operators import _is_number_value
from sb3_guider.evolution.restricted import FUNCTION_NAME, random_situations
from sb3_guider.evolution.risk import deploy_unchecked
from sb3_guider.evolution.validation import CachedValidator, ValidationResult

#: Seed blocks inside EVOLUTION_SEEDS: ``block + 1000 * robots + trial`` (the old 12-robot fitness used the start).
SEARCH_BLOCK = EVOLUTION_SEEDS.start + 100_000
HELDOUT_BLOCK = EVOLUTION_SEEDS.start + 500_000
#: Per condition at most this many seeds in a block.
BLOCK_STRIDE = 1000


@dataclass(frozen=True)
class ScenarioSet:
    """
    The scenarios a candidate is played on: every robot count of the world's test protocol, ``trials`` seeds each.

    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param trials: Seeds per robot count.
    :param block: First seed of the block (``SEARCH_BLOCK`` or ``HELDOUT_BLOCK``).
    :param robots: Robot counts (default 3 to 12, the test's).
    :param obstacles: Static obstacles (the test's 6).
    :param max_steps: Step cap (the test's 360).
    :param offset: First trial inside each condition's block (fresh scenarios of the same block).
    """

    world: str
    trials: int
    block: int = SEARCH_BLOCK
    robots: tuple[int, ...] = tuple(range(3, 13))
    obstacles: int = 6
    max_steps: int = 360
    offset: int = 0

    def __post_init__(self) -> None:
        if self.world not in ("maritime", "terrestrial"):
            raise ValueError(f"world must be 'maritime' or 'terrestrial', got {self.world!r}")
        if self.trials < 1 or self.offset < 0 or self.offset + self.trials > BLOCK_STRIDE:
            raise ValueError(f"trials {self.trials} from offset {self.offset} must fit a block of {BLOCK_STRIDE}")
        last = self.block + BLOCK_STRIDE * (max(self.robots) + 1)
        inside = [r for r in (EVOLUTION_SEEDS, EVALUATION_SEEDS) if r.start <= self.block and last <= r.stop]
        if not inside:
            raise ValueError(f"seed block {self.block} leaves EVOLUTION_SEEDS {EVOLUTION_SEEDS} (search, held-out)"
                             f" and EVALUATION_SEEDS {EVALUATION_SEEDS} (the final test)")  # fmt: skip

    @property
    def vortices(self) -> int:
        """6 on Maritime (the test's), none on Terrestrial."""
        return 6 if self.world == "maritime" else 0

    def conditions(self) -> list[Any]:
        """The :class:`~sb3_guider.evaluation.Condition` of every robot count."""
        from sb3_guider.evaluation import Condition

        out = []
        for n in self.robots:
            start = self.block + BLOCK_STRIDE * n
            out.append(
                Condition(
                    name=f"robots={n}",
                    robots=n,
                    obstacles=self.obstacles,
                    vortices=self.vortices,
                    min_start_goal=40.0,
                    max_steps=self.max_steps,
                    trials=self.offset + self.trials,
                    seed_start=start,
                    seed_stop=start + BLOCK_STRIDE,
                )
            )
        return out

    def describe(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "world": self.world,
            "trials": self.trials,
            "block": self.block,
            "offset": self.offset,
            "robots": list(self.robots),
            "obstacles": self.obstacles,
            "vortices": self.vortices,
            "max_steps": self.max_steps,
        }


def episode_score(success: Sequence[bool], collided: Sequence[bool], times: Sequence[float], cap_seconds: float) -> float:
    """Eq. 5 on one episode (see the module docstring)."""
    arrived = [t for t, ok in zip(times, success, strict=True) if ok]
    act = float(np.mean(arrived)) if arrived else cap_seconds
    return float(all(success)) - 2.0 * float(np.mean(collided)) - 0.5 * act / 60.0


@dataclass
class Episodes:
    """
    Per-episode outcomes of one adapter on a :class:`ScenarioSet`, in (checkpoint, condition, trial) order.

    :param scores: Eq. 5 per episode.
    :param tsr: 1 when every robot arrived.
    :param cr: Share of robots that collided.
    :param arrived_times: Mean completion time of the arrived robots (NaN when none).
    :param seconds: Wall time of the run.
    """

    scores: np.ndarray
    tsr: np.ndarray
    cr: np.ndarray
    arrived_times: np.ndarray
    seconds: float = 0.0

    def summary(self) -> dict[str, float]:
        """Mean fitness, its standard error, TSR, CR and ACT."""
        n = len(self.scores)
        act = self.arrived_times[np.isfinite(self.arrived_times)]
        return {
            "fitness": float(self.scores.mean()),
            "se": float(self.scores.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan,
            "tsr": float(self.tsr.mean()),
            "cr": float(self.cr.mean()),
            "act": float(act.mean()) if len(act) else math.nan,
            "episodes": float(n),
            "seconds": round(self.seconds, 2),
        }


def _veto_record(pgm: str, threshold: float, penalty: float) -> dict[str, Any]:
    """The JSON form of a veto (the penalty only where set, so earlier searches' records and hashes stay)."""
    record: dict[str, Any] = {"pgm": str(pgm), "threshold": float(threshold)}
    if penalty:
        record["penalty"] = float(penalty)
    return record


class EpisodeRunner:
    """
    Plays risk adapters with fixed Phase-1 checkpoints on a scenario set, in this process (one torch thread).

    :param checkpoints: Phase-1 IQN checkpoints (``>= 2`` different training seeds for the search).
    :param scenarios: The scenario set.
    :param device: Torch device.
    :param veto: A ``pgm.pt`` with a safety head whose collision veto acts in every episode (GUIDER's deployed form,
        so candidates are ranked as they will be deployed), or ``None``.
    :param veto_threshold: Collision probability above which the veto takes an action out of the argmax.
    :param veto_penalty: Weight of the collision probability under the threshold (``SafetyVeto``'s ``penalty``).
    """

    def __init__(
        self,
        checkpoints: Sequence[str],
        scenarios: ScenarioSet,
        device: str = "cpu",
        veto: str | None = None,
        veto_threshold: float = 0.5,
        veto_penalty: float = 0.0,
    ) -> None:
        from sb3_guider.evaluation.methods import make_veto

        if not checkpoints:
            raise ValueError("give at least one Phase-1 checkpoint")
        self.checkpoints = [str(c) for c in checkpoints]
        self.scenarios = scenarios
        self.device = device
        self.veto = None if veto is None else str(veto)
        self.veto_threshold = float(veto_threshold)
        self.veto_penalty = float(veto_penalty)
        # a missing file, a PGM without safety head or a bad penalty: now
        self._veto = make_veto(self.veto, self.veto_threshold, self.veto_penalty)
        self._models: dict[str, Any] = {}
        self._worlds: dict[str, Any] = {}

    def _model(self, checkpoint: str) -> Any:
        if checkpoint not in self._models:
            from sb3_guider.iqn import IQN

            self._models[checkpoint] = IQN.load(checkpoint, device=self.device)
        return self._models[checkpoint]

    def _world(self, condition: Any) -> Any:
        from sb3_guider.evaluation.runner import make_world

        if condition.name not in self._worlds:
            self._worlds[condition.name] = make_world(self.scenarios.world, "paper", condition)
        return self._worlds[condition.name]

    def run(self, make_adapter: Callable[[], Any]) -> Episodes:
        """
        Every episode of the set with a fresh adapter per checkpoint.

        :param make_adapter: Builds the risk adapter (``FunctionRisk``, ``AdaRisk``, ``ARTRisk``, ``ConstantRisk``).
        """
        import torch

        from sb3_guider.evaluation.methods import RiskAdaptedModel
        from sb3_guider.evaluation.runner import run_episode

        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        start = time.perf_counter()
        scores, tsr, cr, times = [], [], [], []
        try:
            for checkpoint in self.checkpoints:
                method = RiskAdaptedModel(self._model(checkpoint), make_adapter(), self._veto)
                for condition in self.scenarios.conditions():
                    world = self._world(condition)
                    cap = condition.max_steps * world.physics.decision_period
                    for trial in range(self.scenarios.offset, self.scenarios.offset + self.scenarios.trials):
                        run_episode(world, method, seed=condition.seed_start + trial)
                        reached, collided = world.reached[0], world.collided[0]
                        success = reached & ~collided
                        t = np.asarray(world.episode_lengths[0], dtype=float) * world.physics.decision_period
                        scores.append(episode_score(list(success), list(collided), list(t), cap))
                        tsr.append(float(success.all()))
                        cr.append(float(collided.mean()))
                        times.append(float(t[success].mean()) if success.any() else math.nan)
        finally:
            torch.set_num_threads(threads)
        return Episodes(np.asarray(scores), np.asarray(tsr), np.asarray(cr), np.asarray(times), time.perf_counter() - start)

    def run_program(self, source: str) -> Episodes:
        """Every episode with a validated program as the adapter."""
        return self.run(lambda: deploy_unchecked(source))

    def describe(self) -> dict[str, Any]:
        """JSON form."""
        described: dict[str, Any] = {"checkpoints": self.checkpoints, "scenarios": self.scenarios.describe()}
        if self.veto is not None:  # absent without a veto, so searches of earlier versions resume
            described["veto"] = _veto_record(self.veto, self.veto_threshold, self.veto_penalty)
        return described


# --------------------------------------------------------------------------------------------- behaviour


_BATTERY = None


def behaviour_signature(source: str, n: int = 300) -> str:
    """
    A program's behaviour: SHA-256 of its α (rounded to 1e-4, failures as the fallback's marker) on a fixed
    battery of ``n`` situations (the sandbox's edge cases and random ones over the full ranges, seed 11).

    Two programs with equal signatures are treated as the same candidate (scored once).

    :param source: A validated program.
    :param n: Random situations of the battery.
    """
    global _BATTERY
    if _BATTERY is None or len(_BATTERY) < n:
        _BATTERY = random_situations(n, 11)
    adapter = deploy_unchecked(source)
    values = []
    for situation in _BATTERY:
        value = adapter.safe_call(situation)
        values.append("x" if value is None else f"{round(value, 4):.4f}")
    return hashlib.sha256(",".join(values).encode()).hexdigest()


def constant_value(source: str) -> float | None:
    """The α of a program that returns the same α on the whole behaviour battery (a constant), else ``None``."""
    global _BATTERY
    if _BATTERY is None:
        _BATTERY = random_situations(300, 11)
    adapter = deploy_unchecked(source)
    values = {adapter.safe_call(s) for s in _BATTERY}
    return values.pop() if len(values) == 1 and None not in values else None


# ----------------------------------------------------------------------------------------------- constants


@dataclass(frozen=True)
class Constant:
    """
    A tunable number of a program.

    :param key: ``NAME`` for a module constant, ``#k`` for the k-th inline literal.
    :param value: Its value in the program.
    :param low: Lower bound of the search.
    :param high: Upper bound.
    :param log: Search on a log scale.
    """

    key: str
    value: float
    low: float
    high: float
    log: bool


#: Module constants whose names mark a CVaR level: searched in [0.001, 1].
LEVEL_NAMES = ("ALPHA", "LOW", "HIGH", "LEVEL", "FLOOR", "CEIL")
#: Inline literals never tuned: clamps and identities.
FIXED_LITERALS = frozenset({0.0, 1.0, -1.0, 0.001, 1e-6, 1e-9, 30.0, -30.0})


def _range_bound_ids(tree: ast.AST) -> set[int]:
    ids: set[int] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "range":
            ids |= {id(a) for arg in node.args for a in ast.walk(arg)}
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
            ids |= {id(a) for a in ast.walk(node.right)}  # exponents stay (the power rule bounds them)
        if isinstance(node, ast.Subscript):
            ids |= {id(a) for a in ast.walk(node.slice)}  # indices stay integers
    return ids


def _bounds(key: str, value: float) -> Constant:
    if key.upper().startswith(LEVEL_NAMES) or (not key.startswith("#") and 0.0 <= value <= 1.0 and "LEVEL" in key):
        return Constant(key, value, 0.001, 1.0, False)
    magnitude = abs(value)
    low, high = magnitude / 5.0, magnitude * 5.0
    if value < 0:
        return Constant(key, value, -high, -low, False)
    return Constant(key, value, low, high, True)


def tunable_constants(source: str, max_constants: int = 4) -> list[Constant]:
    """
    The numbers the tuner may change: the module's numeric constants (``THRESHOLD = 4.0``) when there are any,
    otherwise the function's inline float/int literals that are not clamps (0, 1, 0.001, ±30), ``range`` bounds,
    exponents or indices; at most ``max_constants``, in source order.

    :param source: A validated program.
    :param max_constants: Budget of dimensions.
    """
    tree = ast.parse(source)
    found: list[Constant] = []
    for statement in tree.body:
        if isinstance(statement, ast.Assign) and isinstance(statement.targets[0], ast.Name):
            value = _literal(statement.value)
            if value is not None and value != 0.0:
                found.append(_bounds(statement.targets[0].id, value))
    if found:
        return found[:max_constants]
    skip = _range_bound_ids(tree)
    k = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and _is_number_value(node.value):
            if id(node) not in skip and float(node.value) not in FIXED_LITERALS:
                found.append(_bounds(f"#{k}", float(node.value)))
            k += 1
    return found[:max_constants]


def _literal(node: ast.expr) -> float | None:
    sign = 1.0
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
        sign, node = -1.0, node.operand
    if isinstance(node, ast.Constant) and _is_number_value(node.value):
        return sign * float(node.value)
    return None


def substitute(source: str, values: dict[str, float]) -> str:
    """
    The program with the given constants replaced (keys as :func:`tunable_constants` names them).

    :param source: The program.
    :param values: ``{key: new value}``.
    """
    tree = ast.parse(source)
    for statement in tree.body:
        if isinstance(statement, ast.Assign) and isinstance(statement.targets[0], ast.Name):
            name = statement.targets[0].id
            if name in values:
                statement.value = ast.Constant(round(float(values[name]), 5))
    k = 0
    for node in ast.walk(tree):
        if isinstance(node, ast.Constant) and _is_number_value(node.value):
            key = f"#{k}"
            if key in values:
                node.value = round(float(values[key]), 5)
            k += 1
    return ast.unparse(ast.fix_missing_locations(tree)) + "\n"


class ConstantTuner:
    """
    Optuna over a program's constants (its structure fixed), maximising the mean episode score on the search set.

    The first trial is the program as written; the sampler is seeded from ``seed`` and the program's hash, so the
    same program gets the same trials in every run. Each tuned variant passes the sandbox before it is played.

    :param runner: Plays programs on the search scenarios.
    :param trials: Optuna trials per candidate (1 = no tuning).
    :param sampler: ``"tpe"`` or ``"cmaes"`` (needs the ``cmaes`` package).
    :param seed: Seed of the samplers.
    :param validator: The sandbox gate.
    :param max_constants: Dimensions at most.
    """

    def __init__(
        self,
        runner: EpisodeRunner,
        trials: int = 5,
        sampler: str = "tpe",
        seed: int = 0,
        validator: Callable[[str], ValidationResult] | None = None,
        max_constants: int = 4,
    ) -> None:
        if trials < 1:
            raise ValueError(f"trials must be >= 1, got {trials}")
        if sampler not in ("tpe", "cmaes"):
            raise ValueError(f"sampler must be 'tpe' or 'cmaes', got {sampler!r}")
        self.runner = runner
        self.trials = trials
        self.sampler = sampler
        self.seed = seed
        self.validator = validator or CachedValidator()
        self.max_constants = max_constants

    def _make_sampler(self, seed: int) -> Any:
        import optuna

        if self.sampler == "cmaes":
            return optuna.samplers.CmaEsSampler(seed=seed, warn_independent_sampling=False)
        return optuna.samplers.TPESampler(seed=seed, n_startup_trials=max(2, self.trials // 2))

    def tune(self, source: str) -> tuple[str, Episodes, dict[str, Any]]:
        """
        The best variant of ``source``, its episodes and the record of the study.

        :param source: A validated program.
        """
        constants = tunable_constants(source, self.max_constants)
        base = self.runner.run_program(source)
        record: dict[str, Any] = {"constants": [c.key for c in constants], "trials": [base.summary()["fitness"]]}
        if not constants or self.trials <= 1:
            return source, base, record
        import optuna

        optuna.logging.set_verbosity(optuna.logging.WARNING)
        seed = int(program_hash(source)[:8], 16) ^ self.seed
        study = optuna.create_study(direction="maximize", sampler=self._make_sampler(seed))
        study.enqueue_trial({c.key: c.value for c in constants})
        best = (base.summary()["fitness"], source, base)
        rejected = 0
        for index in range(self.trials):
            trial = study.ask()
            values = {c.key: trial.suggest_float(c.key, c.low, c.high, log=c.log) for c in constants}
            if index == 0:
                study.tell(trial, best[0])  # the program as written, already played
                continue
            candidate = substitute(source, values)
            verdict = self.validator(candidate)
            if not verdict.ok:
                rejected += 1
                study.tell(trial, state=optuna.trial.TrialState.FAIL)
                continue
            episodes = self.runner.run_program(candidate)
            value = episodes.summary()["fitness"]
            record["trials"].append(value)
            study.tell(trial, value)
            if value > best[0]:
                best = (value, candidate, episodes)
        record["rejected"] = rejected
        record["best_values"] = {k: round(v, 5) for k, v in study.best_params.items()} if study.best_trial else {}
        return best[1], best[2], record


# ------------------------------------------------------------------------------------------------- fitness


class MixFitness:
    """
    The search's fitness: each candidate tuned (:class:`ConstantTuner`) and scored on the search scenarios, all
    candidates on the same episodes; a program that behaves like one scored before gets its score (and its tuned
    form) without playing.

    Scores carry ``se`` (standard error of the mean episode score), ``tsr``, ``cr``, ``act``, ``episodes`` and the
    per-episode scores (``FitnessResult.episodes``) for paired comparisons.

    :param runner: Search scenarios and checkpoints.
    :param tuner: The constants' optimiser (``None``: no tuning).
    :param cache: A JSON-lines file of the behaviours scored so far (a resumed search then answers a duplicate of a
        program scored before the kill exactly as the uninterrupted one did).
    """

    def __init__(self, runner: EpisodeRunner, tuner: ConstantTuner | None = None, cache: str | None = None) -> None:
        self.runner = runner
        self.tuner = tuner
        self.by_behaviour: dict[str, tuple[str, FitnessResult]] = {}  # signature -> (program hash, result)
        self.played = 0  # candidates actually played (not deduplicated)
        self.cache = cache
        if cache is not None:
            from pathlib import Path

            path = Path(cache)
            for text in path.read_text().splitlines() if path.exists() else []:
                try:
                    line = json.loads(text)
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
                result = FitnessResult(line["fitness"], line["metrics"], tuple(line["episodes"]), line.get("source"))
                for signature in line["signatures"]:
                    self.by_behaviour[signature] = (line["hash"], result)

    def _remember(self, signatures: list[str], key: str, result: FitnessResult) -> None:
        for signature in signatures:
            self.by_behaviour[signature] = (key, result)
        if self.cache is not None:
            entry = {
                "signatures": signatures,
                "hash": key,
                "fitness": result.fitness,
                "metrics": result.metrics,
                "episodes": list(result.episodes),
                "source": result.source,
            }
            with open(self.cache, "a") as handle:
                handle.write(json.dumps(entry) + "\n")

    def describe(self) -> dict[str, Any]:
        """Settings a resumed run must share."""
        tuner = None if self.tuner is None else {"trials": self.tuner.trials, "sampler": self.tuner.sampler}
        return {"fitness": {"kind": "mix", **self.runner.describe(), "tuner": tuner}}

    def __call__(self, sources: Sequence[str]) -> list[FitnessResult]:
        """Scores of a batch (one candidate after the other)."""
        results = []
        for source in sources:
            signature = behaviour_signature(source)
            key = program_hash(source)
            if signature in self.by_behaviour:
                first, known = self.by_behaviour[signature]
                metrics = known.metrics if first == key else {**known.metrics, "duplicate": 1.0}
                results.append(FitnessResult(known.fitness, metrics, known.episodes, known.source))
                continue
            if self.tuner is not None:
                tuned, episodes, record = self.tuner.tune(source)
            else:
                tuned, episodes, record = source, self.runner.run_program(source), {}
            summary = episodes.summary()
            metrics = {k: v for k, v in summary.items() if k != "fitness"}
            metrics["tuning_trials"] = float(len(record.get("trials", [1])))
            result = FitnessResult(
                summary["fitness"],
                metrics,
                tuple(round(float(x), 6) for x in episodes.scores),
                tuned if tuned != source else None,
            )
            self.played += 1
            signatures = [signature] if tuned == source else [signature, behaviour_signature(tuned)]
            self._remember(signatures, key, result)
            results.append(result)
        return results


# -------------------------------------------------------------------------------------------- comparisons


def episodes_for_se(scores: Sequence[float], target_se: float) -> int:
    """
    Episodes needed for a standard error of ``target_se`` given a pilot's per-episode scores (or paired differences).

    :param scores: The pilot's values.
    :param target_se: Wanted standard error.
    """
    sd = float(np.std(np.asarray(scores, dtype=float), ddof=1))
    return max(2, math.ceil((sd / target_se) ** 2))


@dataclass
class Finalist:
    """A program re-scored on held-out scenarios."""

    name: str
    source: str
    search_fitness: float | None
    heldout: dict[str, float] = field(default_factory=dict)
    episodes: tuple[float, ...] = ()


def rescore_finalists(
    candidates: dict[str, tuple[str, float | None]], runner: EpisodeRunner, reference: str | None = None
) -> dict[str, Any]:
    """
    Play every finalist on the held-out scenarios; the winner is the best there (not in the search).

    :param candidates: ``{name: (source, search fitness)}``.
    :param runner: On held-out scenarios (another seed block than the search's).
    :param reference: Name of the candidate the others are compared with, paired (e.g. Ada's rule).
    :return: ``{"winner": name, "finalists": [...], "paired_vs_reference": {...}}``.
    """
    finalists = []
    for name, (source, search_fitness) in candidates.items():
        episodes = runner.run_program(source)
        finalists.append(Finalist(name, source, search_fitness, episodes.summary(), tuple(episodes.scores)))
    winner = max(finalists, key=lambda f: f.heldout["fitness"])
    out: dict[str, Any] = {
        "winner": winner.name,
        "scenarios": runner.describe(),
        "finalists": [
            {"name": f.name, "search_fitness": f.search_fitness, "heldout": f.heldout, "source": f.source} for f in finalists
        ],
    }
    if reference is not None:
        ref = next(f for f in finalists if f.name == reference)
        out["paired_vs_reference"] = {
            f.name: paired_bootstrap(f.episodes, ref.episodes) for f in finalists if f.name != reference
        }
    return out


def function_source(source: str) -> str:
    """The program's text as stored (ensures it defines ``risk_alpha``)."""
    if f"def {FUNCTION_NAME}" not in source:
        raise ValueError(f"a program defines {FUNCTION_NAME}(s)")
    return source


def dumps(data: Any) -> str:
    """JSON with NaN written as null."""
    return json.dumps(data, indent=2, default=float, allow_nan=False) if _finite(data) else json.dumps(_clean(data), indent=2)


def _finite(data: Any) -> bool:
    try:
        json.dumps(data, allow_nan=False, default=float)
        return True
    except ValueError:
        return False


def _clean(data: Any) -> Any:
    if isinstance(data, float) and not math.isfinite(data):
        return None
    if isinstance(data, dict):
        return {k: _clean(v) for k, v in data.items()}
    if isinstance(data, (list, tuple)):
        return [_clean(v) for v in data]
    return data


# ------------------------------------------------------------------------------------------------- drivers

#: The test protocols' seed blocks (``zoo_configs/eval/<world>.yml``: block + 1000 x robots).
TEST_BLOCKS = {"maritime": 2_100_000, "terrestrial": 2_200_000}


def run_search(
    world: str,
    checkpoints: Sequence[str],
    out: str,
    population: int = 8,
    generations: int = 3,
    seed: int = 0,
    tuning_trials: int = 5,
    sampler: str = "tpe",
    target_se: float = 0.03,
    min_trials: int = 1,
    max_trials: int = 3,
    heldout_trials: int = 4,
    finalists: int = 3,
    progress: Callable[[str], None] | None = print,
    max_steps: int = 360,
    veto: str | None = None,
    veto_threshold: float = 0.5,
    veto_penalty: float = 0.0,
) -> dict[str, Any]:
    """
    The whole search: pilot (measured noise chooses the episodes), GA over structure with tuned constants, held-out
    re-score of the finalists, report. Resumable: rerun the same command.

    :param world: ``"maritime"`` or ``"terrestrial"``.
    :param checkpoints: Phase-1 checkpoints (>= 2 training seeds).
    :param out: Output folder.
    :param population: GA population (the library's first ``population`` seeds start it).
    :param generations: Generations, the seeds included.
    :param seed: Seed of the GA and the samplers.
    :param tuning_trials: Optuna trials per candidate.
    :param sampler: ``"tpe"`` or ``"cmaes"``.
    :param target_se: Wanted standard error of a paired difference of two candidates (sets the trials).
    :param min_trials: Fewest seeds per (checkpoint, robot count).
    :param max_trials: Most seeds per (checkpoint, robot count) (the CPU budget).
    :param heldout_trials: Seeds per (checkpoint, robot count) of the held-out re-score.
    :param finalists: Evolved programs re-scored (besides Ada's rule and the best constant).
    :param progress: Where progress lines go.
    :param max_steps: Step cap of every episode (the test's 360; shorter only for smoke runs).
    :param veto: A ``pgm.pt`` with a safety head: every episode (pilot, search, held-out) is played under its
        collision veto, as GUIDER deploys the winner; ``None`` plays without one.
    :param veto_threshold: The veto's threshold.
    :param veto_penalty: The veto's risk penalty under the threshold.
    """
    from pathlib import Path

    from sb3_guider.common.risk import ConstantRisk
    from sb3_guider.common.risk_adapters import AdaRisk
    from sb3_guider.evaluation.compare import ADA_PROGRAM
    from sb3_guider.evolution.ga import EvolutionConfig, run_evolution
    from sb3_guider.evolution.operators import ProgramOperator
    from sb3_guider.evolution.report import write_report

    say = progress or (lambda line: None)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    if len(set(checkpoints)) < 2:
        raise ValueError("the search needs >= 2 Phase-1 checkpoints (different training seeds)")
    started = time.perf_counter()

    def runner_on(scenarios: ScenarioSet) -> EpisodeRunner:
        return EpisodeRunner(checkpoints, scenarios, veto=veto, veto_threshold=veto_threshold, veto_penalty=veto_penalty)

    # 1. Pilot: the noise of a paired difference on the search scenarios chooses the number of seeds.
    pilot_path = folder / "noise.json"
    if pilot_path.exists():
        noise = json.loads(pilot_path.read_text())
    else:
        pilot = runner_on(ScenarioSet(world, min_trials, max_steps=max_steps))
        ada = pilot.run(lambda: AdaRisk())
        constant = pilot.run(lambda: ConstantRisk(0.25))
        diff = ada.scores - constant.scores
        per_seed = len(checkpoints) * len(pilot.scenarios.robots)
        needed = episodes_for_se(diff, target_se)
        trials = int(min(max_trials, max(min_trials, math.ceil(needed / per_seed))))
        noise = {
            "pilot_episodes": len(diff),
            "episode_sd": float(ada.scores.std(ddof=1)),
            "paired_difference_sd": float(diff.std(ddof=1)),
            "target_se": target_se,
            "episodes_needed": needed,
            "trials_per_condition": trials,
            "episodes_used": trials * per_seed,
            "se_of_a_score": float(ada.scores.std(ddof=1)) / math.sqrt(trials * per_seed),
            "se_of_a_paired_difference": float(diff.std(ddof=1)) / math.sqrt(trials * per_seed),
            "pilot_seconds": round(ada.seconds + constant.seconds, 1),
        }
        pilot_path.write_text(json.dumps(noise, indent=2))
    say(f"noise: {noise}")
    validator = CachedValidator(workers=1)
    runner = runner_on(ScenarioSet(world, int(noise["trials_per_condition"]), max_steps=max_steps))
    tuner = ConstantTuner(runner, tuning_trials, sampler, seed, validator, max_constants=5)
    fitness = MixFitness(runner, tuner, cache=str(folder / "behaviours.jsonl"))
    config = EvolutionConfig(population=population, generations=generations, elites=1, seed=seed)

    def report_generation(generation: Any) -> None:
        best = generation.best
        say(
            f"generation {generation.index}: best {best.fitness:.4f} ± {best.metrics.get('se', math.nan):.4f} "
            f"({best.id}), discarded {len(generation.discarded)}, {time.perf_counter() - started:.0f} s"
        )

    result = run_evolution(
        config,
        ProgramOperator(parametric=True),
        fitness,
        out=folder,
        validator=validator,
        description=fitness.describe(),
        progress=report_generation,
        score_batch=1,
    )
    search_seconds = time.perf_counter() - started
    report = write_report(result, folder)
    # 2. Finalists: the best distinct behaviours of the run, Ada's rule and the best constant, on fresh scenarios.
    members = sorted(
        {program_hash(i.source): i for g in result.generations for i in g.population}.values(),
        key=lambda i: -(i.fitness if i.fitness is not None else -math.inf),
    )
    chosen: dict[str, tuple[str, float | None]] = {}
    seen: set[str] = set()
    for member in members:
        signature = behaviour_signature(member.source)
        if signature in seen:
            continue
        seen.add(signature)
        if len(chosen) < finalists:
            chosen[f"evolved:{member.id}"] = (member.source, member.fitness)
    constants = [i for i in members if constant_value(i.source) is not None]
    if constants:
        chosen["best-constant"] = (constants[0].source, constants[0].fitness)
    chosen["ada"] = (ADA_PROGRAM, None)
    heldout = runner_on(ScenarioSet(world, heldout_trials, block=HELDOUT_BLOCK, max_steps=max_steps))
    finals = rescore_finalists(chosen, heldout, reference="ada")
    total_seconds = time.perf_counter() - started
    winner = dict(chosen)[finals["winner"]][0]
    (folder / "winner").mkdir(exist_ok=True)  # best_risk_alpha.py: the file name the linters know as a program
    (folder / "winner" / "best_risk_alpha.py").write_text(f"# winner of the held-out re-score: {finals['winner']}\n" + winner)
    summary = {
        "world": world,
        "veto": None if veto is None else _veto_record(veto, veto_threshold, veto_penalty),
        "noise": noise,
        "search_seconds": round(search_seconds, 1),
        "total_seconds": round(total_seconds, 1),
        "candidates_played": fitness.played,
        "discarded_share": report["discarded_share"],
        "fitness_per_generation": report["fitness_per_generation"],
        "finalists": finals,
    }
    (folder / "search.json").write_text(dumps(summary))
    plot_search(str(folder))
    say(f"winner {finals['winner']}; search {search_seconds:.0f} s, total {total_seconds:.0f} s")
    return summary


def plot_search(out: str, path: str | None = None) -> str:
    """
    The fitness curve of a search folder: best (± its standard error) and mean per generation on the search
    scenarios, every candidate as a dot, and the finalists' held-out scores at the end.

    :param out: The search folder (``generations.jsonl``, ``search.json`` if finished).
    :param path: The PNG (default ``<out>/fitness_curve.png``).
    """
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = Path(out)
    rows = [json.loads(line) for line in (folder / "generations.jsonl").read_text().splitlines() if line.strip()]
    figure, axis = plt.subplots(figsize=(6, 3.6))
    best, se, mean = [], [], []
    for row in rows:
        members = row["population"]
        top = max(members, key=lambda m: m["fitness"])
        best.append(top["fitness"])
        se.append(top["metrics"].get("se", 0.0))
        mean.append(row["fitness"]["mean"])
        axis.scatter([row["generation"]] * len(members), [m["fitness"] for m in members], s=8, color="grey", alpha=0.5)
    generations = [row["generation"] for row in rows]
    axis.errorbar(generations, best, yerr=se, marker="o", capsize=3, label="best (± SE), search scenarios")
    axis.plot(generations, mean, marker=".", label="mean")
    summary = folder / "search.json"
    if summary.exists():
        finals = json.loads(summary.read_text())["finalists"]["finalists"]
        x = generations[-1] + 0.6
        for k, final in enumerate(finals):
            held = final["heldout"]
            axis.errorbar([x + 0.08 * k], [held["fitness"]], yerr=[held["se"]], fmt="s", capsize=2, markersize=4)
            axis.annotate(final["name"].replace("evolved:", ""), (x + 0.08 * k, held["fitness"]), fontsize=6, rotation=60)
        axis.axvline(generations[-1] + 0.3, color="k", lw=0.5, ls=":")
        axis.text(x, axis.get_ylim()[0], "held-out", fontsize=7)
    axis.set_xlabel("generation")
    axis.set_ylabel("Eq. 5 per episode (mean)")
    axis.legend(fontsize=7, loc="lower left")
    figure.tight_layout()
    target = Path(path) if path else folder / "fitness_curve.png"
    figure.savefig(target, dpi=110)
    plt.close(figure)
    return str(target)


def prove(
    world: str,
    program: str,
    constant_alpha: float,
    checkpoints: Sequence[str],
    trials: int,
    out: str | None = None,
    offset: int = 0,
    with_art: bool = True,
    filename: str = "proof.json",
    veto: str | None = None,
    veto_threshold: float = 0.5,
    veto_penalty: float = 0.0,
) -> dict[str, Any]:
    """
    The final comparison on the world's test scenarios (``EVALUATION_SEEDS``, the test protocol's seed blocks):
    the evolved program against Ada's rule, the best constant and ART-IQN's forecaster, every checkpoint, paired per
    episode with bootstrap intervals, and Table-3 style means ± SD across checkpoints.

    :param world: The world.
    :param program: The evolved program.
    :param constant_alpha: The best constant α of the search.
    :param checkpoints: Phase-1 checkpoints (the five training seeds).
    :param trials: Test seeds per (checkpoint, robot count).
    :param out: Folder for the result (optional).
    :param offset: First test seed per condition (a replication on further seeds).
    :param with_art: Include ART-IQN's forecaster.
    :param filename: File name of the result in ``out``.
    :param veto: A ``pgm.pt`` with a safety head whose collision veto acts for every rule (GUIDER's deployed form).
    :param veto_threshold: The veto's threshold.
    :param veto_penalty: The veto's risk penalty under the threshold.
    """
    from pathlib import Path

    from sb3_guider.common.risk import ConstantRisk
    from sb3_guider.common.risk_adapters import AdaRisk, ARTRisk

    scenarios = ScenarioSet(world, trials, block=TEST_BLOCKS[world], offset=offset)
    methods: dict[str, Callable[[], Any]] = {
        "evolved": lambda: deploy_unchecked(program),
        "ada": lambda: AdaRisk(),
        f"constant {constant_alpha:g}": lambda: ConstantRisk(constant_alpha),
        "art": lambda: ARTRisk(),
    }
    if not with_art:
        del methods["art"]
    per_checkpoint: dict[str, list[Episodes]] = {name: [] for name in methods}
    for checkpoint in checkpoints:
        runner = EpisodeRunner([checkpoint], scenarios, veto=veto, veto_threshold=veto_threshold, veto_penalty=veto_penalty)
        for name, make in methods.items():
            per_checkpoint[name].append(runner.run(make))
    scores = {name: np.concatenate([e.scores for e in runs]) for name, runs in per_checkpoint.items()}
    table = {}
    for name, runs in per_checkpoint.items():
        rows = [r.summary() for r in runs]
        table[name] = {
            metric: {"mean": float(np.mean([r[metric] for r in rows])), "sd": float(np.std([r[metric] for r in rows], ddof=1))}
            for metric in ("fitness", "tsr", "cr", "act")
        }
    paired = {name: paired_bootstrap(list(scores["evolved"]), list(scores[name])) for name in methods if name != "evolved"}
    result = {
        "world": world,
        "scenarios": scenarios.describe(),
        "checkpoints": list(checkpoints),
        "veto": None if veto is None else _veto_record(veto, veto_threshold, veto_penalty),
        "episodes_per_method": len(scores["evolved"]),
        "table": table,
        "evolved_minus": paired,
        "episode_scores": {key: [round(float(x), 6) for x in v] for key, v in scores.items()},
    }
    if out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / filename).write_text(dumps(result))
    return result
