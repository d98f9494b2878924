"""``validate_program``: the gate every generated program passes before it is evaluated or deployed.

Three layers, cheapest first (see :mod:`sb3_guider.evolution.restricted` for what each one stops):

1. our static AST rules (allow-list of syntax, names, attributes, calls, bounded ``range``);
2. RestrictedPython's compiler (its own refusals, plus run-time guards on attribute reads, subscripts and iteration);
3. unit tests on random situations in a fresh child interpreter (``python -I``) with ``RLIMIT_CPU``, ``RLIMIT_AS``,
   ``RLIMIT_FSIZE = 0`` and a wall-time limit enforced by a kill from this process: outputs must be finite numbers in
   [0, 1]; a call on the most crowded scenes may execute at most ``max_call_lines`` Python lines (counted, so the
   verdict is the same on every machine and under any load) and its median time must stay under ``max_call_us``
   microseconds (a wide backstop for work inside C calls, which the count does not see).

The child is a plain ``subprocess`` running ``restricted.py`` as a script rather than a ``multiprocessing`` "spawn"
worker: a spawned worker re-imports the ``sb3_guider`` package (torch, several seconds) and the parent's main module,
whereas the script imports numpy, RestrictedPython and ``guider_envs.observation`` only (about 0.4 s).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from sb3_guider.evolution.restricted import (
    ProgramRejected,
    check_static,
    compile_program,
)

_CHILD_SCRIPT = Path(__file__).with_name("restricted.py")

#: Layer names used in :class:`ValidationResult`.
STATIC, RESTRICTED, SANDBOX = "static", "restricted", "sandbox"


@dataclass(frozen=True)
class SandboxLimits:
    """
    Limits and test sizes of the child-process layer.

    :param wall_seconds: Wall time of the whole child (start-up included) before it is killed.
    :param cpu_seconds: CPU seconds the child may use after its imports (``RLIMIT_CPU``).
    :param memory_mb: Address space the child may add after its imports (``RLIMIT_AS``).
    :param n_situations: Random test situations (5 edge cases come on top).
    :param seed: Seed of the test situations (the same for every program, so verdicts are reproducible).
    :param timing_calls: Calls timed for the per-call time backstop.
    :param max_call_lines: Most Python lines one call may execute on the most crowded scenes.
    :param max_call_us: Largest allowed median time of one call, in microseconds.
    """

    wall_seconds: float = 20.0
    cpu_seconds: float = 5.0
    memory_mb: float = 256.0
    n_situations: int = 200
    seed: int = 0
    timing_calls: int = 200
    # The seed library executes 20-624 lines per call on the most crowded scenes (forward_prediction the most, ~70 µs
    # on a quiet core) and a fourfold loop over the objects ~74 000: 2000 lines leaves the seeds a threefold margin.
    max_call_lines: int = 2000
    # ~0.1-0.2 µs per line: a call within the line budget takes ~0.4 ms at most, so 2 ms only stops C-level work
    # (e.g. a list doubled to a million elements in 20 lines) and leaves a fivefold margin for a busy machine.
    max_call_us: float = 2000.0


@dataclass(frozen=True)
class ValidationResult:
    """
    The verdict on one program.

    :param ok: The program passed every layer.
    :param rule: The rule that failed (``syntax``, ``import``, ``while``, ``dunder``, ``attribute``, ``forbidden-name``,
        ``unbounded-range``, ``signature``, ``restricted``, ``runtime-error``, ``non-finite``, ``out-of-range``,
        ``output-type``, ``memory``, ``cpu-time``, ``wall-time``, ``too-slow``, ``crash``, ...), ``None`` if ok.
    :param layer: The layer that decided: ``static``, ``restricted`` or ``sandbox``.
    :param message: Human-readable detail (line number, offending value).
    :param median_us: Median call time measured in the child (passed programs and ``too-slow``).
    :param lines: Most Python lines a call executed on the crowded scenes (passed programs and ``too-slow``).
    """

    ok: bool
    rule: str | None
    layer: str
    message: str
    median_us: float | None = None
    lines: int | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON form (checkpoints)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ValidationResult:
        """
        Inverse of :meth:`to_dict`.

        :param data: A dict written by :meth:`to_dict`.
        """
        return cls(**data)


def check_in_process(source: str) -> ValidationResult | None:
    """
    Layers 1 and 2 only (no code of the program runs): the failure, or ``None`` when both pass.

    :param source: The program text.
    """
    try:
        check_static(source)
    except ProgramRejected as error:
        return ValidationResult(False, error.rule, STATIC, error.message)
    except (RecursionError, MemoryError) as error:  # a second net under the depth limit: never a traceback
        return ValidationResult(False, "too-deep", STATIC, f"{type(error).__name__} in the static checks")
    try:
        compile_program(source)
    except ProgramRejected as error:
        layer = RESTRICTED if error.rule == "restricted" else STATIC
        return ValidationResult(False, error.rule, layer, error.message)
    except (RecursionError, MemoryError) as error:
        return ValidationResult(False, "too-deep", RESTRICTED, f"{type(error).__name__} in the restricted compiler")
    return None


def _run_child(source: str, limits: SandboxLimits) -> ValidationResult:
    request = {
        "source": source,
        "memory_mb": limits.memory_mb,
        "cpu_seconds": limits.cpu_seconds,
        "n_situations": limits.n_situations,
        "seed": limits.seed,
        "timing_calls": limits.timing_calls,
        "max_call_lines": limits.max_call_lines,
        "max_call_us": limits.max_call_us,
    }
    # One thread per library in the child: the tests are scalar, and many children run side by side.
    env = {key: value for key, value in os.environ.items() if not key.startswith("PYTHON")}
    env.update({"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
    with tempfile.TemporaryDirectory(prefix="guider-sandbox-") as workdir:
        process = subprocess.Popen(
            [sys.executable, "-I", str(_CHILD_SCRIPT)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            cwd=workdir,
            env=env,
            start_new_session=True,  # a kill of the group takes anything the child started with it
        )
        try:
            stdout, stderr = process.communicate(json.dumps(request).encode(), timeout=limits.wall_seconds)
        except subprocess.TimeoutExpired:
            _kill(process)
            process.communicate()
            return ValidationResult(False, "wall-time", SANDBOX, f"killed after {limits.wall_seconds} s of wall time")
    code = process.returncode
    lines = [line for line in stdout.decode(errors="replace").splitlines() if line.strip()]
    if code == 0 and lines:
        try:
            verdict = json.loads(lines[-1])
            return ValidationResult(
                bool(verdict["ok"]), verdict["rule"], SANDBOX, str(verdict["message"]), verdict["median_us"], verdict["lines"]
            )
        except (json.JSONDecodeError, KeyError, TypeError):
            pass
    tail = stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
    if code in (-signal.SIGXCPU, -signal.SIGKILL) or "SIGXCPU" in tail[0]:
        return ValidationResult(False, "cpu-time", SANDBOX, f"exceeded {limits.cpu_seconds} s of CPU time (exit {code})")
    if "MemoryError" in tail[0]:
        return ValidationResult(False, "memory", SANDBOX, f"exceeded {limits.memory_mb} MiB ({tail[0][:200]})")
    return ValidationResult(False, "crash", SANDBOX, f"child exited with {code}: {tail[0][:300]}")


def _kill(process: subprocess.Popen[bytes]) -> None:
    try:
        os.killpg(process.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass


def validate_program(source: str, limits: SandboxLimits | None = None) -> ValidationResult:
    """
    Run every layer on one program; nothing of the program runs in this process.

    :param source: Python source defining ``def risk_alpha(s) -> float``.
    :param limits: Child-process limits and test sizes (defaults: :class:`SandboxLimits`).
    :return: The verdict, naming the failed rule and layer.
    """
    failure = check_in_process(source)
    if failure is not None:
        return failure
    return _run_child(source, limits or SandboxLimits())


def validate_many(sources: Sequence[str], limits: SandboxLimits | None = None, workers: int = 2) -> list[ValidationResult]:
    """
    :func:`validate_program` on several programs, up to ``workers`` children at a time.

    :param sources: The programs.
    :param limits: Child-process limits.
    :param workers: Children running at once.
    :return: One verdict per program, in order.
    """
    if workers <= 1 or len(sources) <= 1:
        return [validate_program(s, limits) for s in sources]
    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(lambda s: validate_program(s, limits), sources))


#: A validator maps a program to its verdict (tests can pass a cached one).
Validator = Callable[[str], ValidationResult]


class CachedValidator:
    """
    Validation memoised by program text (the verdict only depends on the text and the limits).

    :param limits: Child-process limits.
    :param workers: Children at a time in :meth:`many`.
    """

    def __init__(self, limits: SandboxLimits | None = None, workers: int = 2) -> None:
        self.limits = limits or SandboxLimits()
        self.workers = workers
        self.cache: dict[str, ValidationResult] = {}

    def __call__(self, source: str) -> ValidationResult:
        """Verdict on one program."""
        return self.many([source])[0]

    def many(self, sources: Sequence[str]) -> list[ValidationResult]:
        """Verdicts on several programs (new ones validated in parallel)."""
        missing = list(dict.fromkeys(s for s in sources if s not in self.cache))
        for source, verdict in zip(missing, validate_many(missing, self.limits, self.workers), strict=True):
            self.cache[source] = verdict
        return [self.cache[s] for s in sources]


def _read_source(path_or_source: str | os.PathLike[str]) -> tuple[str, str]:
    if isinstance(path_or_source, os.PathLike) or (
        isinstance(path_or_source, str) and "\n" not in path_or_source and path_or_source.endswith(".py")
    ):
        path = Path(path_or_source)
        return path.read_text(), str(path)
    return str(path_or_source), "<risk_alpha>"
