"""GUIDER's risk-adaptive evolution: a sandboxed program representation, the GA and its operators.

- :func:`validate_program` is the gate of every generated program (our AST rules, RestrictedPython, unit tests in a
  resource-limited child interpreter); :func:`load_validated` deploys a program safely as a ``FunctionRisk``.
- :func:`run_evolution` runs the paper's GA (checkpointed, resumable) with an :class:`Operator`
  (:class:`ProgramOperator` by default, :class:`LLMOperator`) and a fitness (``DeploymentFitness`` for Eq. 5 by
  deployment, in :mod:`sb3_guider.evolution.fitness`; ``ToyFitness`` for tests).
- :mod:`sb3_guider.evolution.search` (issue 25): the low-noise search: the test's mix of conditions with common
  random numbers on several checkpoints, constants tuned by Optuna per candidate, behaviour-identical programs
  scored once, the finalists re-scored on held-out scenarios, the paired proof with bootstrap intervals
  (``python -m sb3_guider.evolution.search {search,prove}``).
"""

from sb3_guider.evolution.ga import (
    EvolutionConfig,
    EvolutionResult,
    FitnessFunction,
    FitnessResult,
    Generation,
    Individual,
    program_hash,
    run_evolution,
)
from sb3_guider.evolution.llm import LLMOperator, extract_code
from sb3_guider.evolution.operators import Operator, OperatorResult, Parent, ProgramOperator, load_seed_library
from sb3_guider.evolution.report import write_report
from sb3_guider.evolution.restricted import ProgramRejected, check_static, compile_program
from sb3_guider.evolution.risk import FunctionRisk, load_validated
from sb3_guider.evolution.validation import CachedValidator, SandboxLimits, ValidationResult, validate_many, validate_program

__all__ = [
    "CachedValidator",
    "EvolutionConfig",
    "EvolutionResult",
    "FitnessFunction",
    "FitnessResult",
    "FunctionRisk",
    "Generation",
    "Individual",
    "LLMOperator",
    "Operator",
    "OperatorResult",
    "Parent",
    "ProgramOperator",
    "ProgramRejected",
    "SandboxLimits",
    "ValidationResult",
    "check_static",
    "compile_program",
    "extract_code",
    "load_seed_library",
    "load_validated",
    "program_hash",
    "run_evolution",
    "validate_many",
    "validate_program",
    "write_report",
]
