"""GUIDER's risk-adaptive evolution: a sandboxed program representation, the GA and its operators (no RL here).

- :func:`validate_program` is the gate of every generated program (our AST rules, RestrictedPython, unit tests in a
  resource-limited child interpreter); :func:`load_validated` deploys a program safely as a :class:`FunctionRisk`.
- :func:`run_evolution` runs the paper's GA (checkpointed, resumable) with an :class:`Operator`
  (:class:`ProgramOperator` by default, :class:`LLMOperator`) and a fitness: the deployment fitness of Eq. 5 is
  :class:`sb3_guider.evaluation.fitness.DeploymentFitness`; :class:`~sb3_guider.evolution.toy_fitness.ToyFitness`
  serves the tests. The low-noise search built on the GA is :mod:`sb3_guider.experiments.risk_search`.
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
