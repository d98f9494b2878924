"""Variation operators behind one interface: the embedded AST :class:`ProgramOperator` (default) and the LLM one.

An operator makes seed programs, crosses two parents and mutates one. Every call takes the generator of the GA, so
a run is deterministic for a fixed seed when the operator is (the program operator is; an LLM is not). An operator
may fail (an LLM reply without code, a server that does not answer): it then returns an :class:`OperatorResult`
with ``source=None`` and the reason, which the GA records; it never invents a program.
"""

from __future__ import annotations

import ast
import copy
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from sb3_guider.common.resources import shipped
from sb3_guider.evolution.restricted import ALLOWED_BUILTINS, FUNCTION_NAME

#: The seed library shipped with the repository (one program per file).
DEFAULT_SEED_DIR = shipped("evolution", "seeds")

#: Instructions a semantic mutation is given (the LLM follows them; the program operator records them).
DEFAULT_INSTRUCTIONS = (
    "increase caution near fast head-on obstacles",
    "be less cautious when the nearest hazard is far or moving away",
    "decay caution as the goal gets closer",
    "use time to collision instead of raw distance",
    "add a rule that forces alpha = 0 when a collision is imminent",
    "predict positions a few steps ahead and use the smallest predicted gap",
)


@dataclass(frozen=True)
class Parent:
    """
    A parent handed to an operator.

    :param source: Its program.
    :param summary: Its performance summary (fitness and metrics), shown to an LLM.
    """

    source: str
    summary: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class OperatorResult:
    """
    What an operator produced.

    :param source: The offspring program, or ``None`` when the operator failed.
    :param error: Why it failed (``None`` on success).
    :param detail: What was done (kind of edit, instruction, prompt version, attempts), kept in the checkpoint.
    """

    source: str | None
    error: str | None = None
    detail: dict[str, Any] = field(default_factory=dict)


@runtime_checkable
class Operator(Protocol):
    """The interface of the variation operators."""

    name: str

    def seed(self, n: int, rng: np.random.Generator) -> list[OperatorResult]:
        """``n`` initial programs."""
        ...

    def crossover(self, first: Parent, second: Parent, rng: np.random.Generator) -> OperatorResult:
        """One offspring combining two parents."""
        ...

    def mutate(self, parent: Parent, rng: np.random.Generator, instruction: str | None = None) -> OperatorResult:
        """One edited copy of a parent."""
        ...


def load_seed_library(directory: str | Path = DEFAULT_SEED_DIR) -> list[tuple[str, str]]:
    """
    The seed programs of a directory, as ``(name, source)`` sorted by file name.

    :param directory: Folder of ``*.py`` files, each defining ``risk_alpha``.
    """
    files = sorted(Path(directory).glob("*.py"))
    if not files:
        raise ValueError(f"no seed programs (*.py) in {directory}")
    return [(f.stem, f.read_text()) for f in files]


# ------------------------------------------------------------------------------------------------- AST helpers


def _function(tree: ast.Module) -> ast.FunctionDef:
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name == FUNCTION_NAME:
            return node
    raise ValueError(f"no function {FUNCTION_NAME}")


def _normalise(source: str) -> ast.Module:
    """Parse and rename the parameter to ``s``, so parents' expressions are interchangeable."""
    tree = ast.parse(source)
    function = _function(tree)
    positional = [*function.args.posonlyargs, *function.args.args]
    old = positional[0].arg
    if old != "s":
        for node in ast.walk(function):
            if isinstance(node, ast.Name) and node.id == old:
                node.id = "s"
        positional[0].arg = "s"
    return tree


def _unparse(tree: ast.Module) -> str:
    return ast.unparse(ast.fix_missing_locations(tree)) + "\n"


def _available_names(tree: ast.Module) -> set[str]:
    names = {"s", "math", *ALLOWED_BUILTINS}
    names |= {n.id for n in ast.walk(tree) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
    return names


def _free_names(node: ast.AST) -> set[str]:
    loaded = {n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load)}
    bound = {n.id for n in ast.walk(node) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}
    return loaded - bound


def _numeric_expressions(function: ast.FunctionDef) -> list[ast.expr]:
    """Sub-expressions that can be swapped: values (not targets, not call names, not attribute bases)."""
    skip: set[int] = set()
    for node in ast.walk(function):
        if isinstance(node, ast.Call):
            skip.add(id(node.func))
        elif isinstance(node, ast.Attribute):
            skip.add(id(node.value))  # s.obstacles: replacing "s" would break the attribute chain
        elif isinstance(node, (ast.For, ast.comprehension)):
            skip.add(id(node.iter))  # keeps iteration over the given lists
        elif isinstance(node, ast.Subscript):
            skip.add(id(node.slice))
    found: list[ast.expr] = []
    for node in ast.walk(function):
        if id(node) in skip or not isinstance(node, ast.expr) or isinstance(getattr(node, "ctx", None), ast.Store):
            continue
        if isinstance(node, (ast.BinOp, ast.Call, ast.Constant, ast.Name, ast.Attribute, ast.IfExp)):
            if isinstance(node, ast.Constant) and not isinstance(node.value, (int, float)):
                continue
            if isinstance(node, ast.Name) and node.id in {*ALLOWED_BUILTINS, "math"}:
                continue
            found.append(node)
    return found


def _replace(root: ast.AST, target: ast.AST, replacement: ast.AST) -> bool:
    for parent in ast.walk(root):
        for name, value in ast.iter_fields(parent):
            if value is target:
                setattr(parent, name, replacement)
                return True
            if isinstance(value, list):
                for i, item in enumerate(value):
                    if item is target:
                        value[i] = replacement
                        return True
    return False


def _statement_lists(function: ast.FunctionDef) -> list[list[ast.stmt]]:
    lists = [function.body]
    for node in ast.walk(function):
        if isinstance(node, (ast.If, ast.For)) and node is not function:
            lists.append(node.body)
            if node.orelse:
                lists.append(node.orelse)
    return lists


def _guard_clauses(function: ast.FunctionDef) -> list[ast.If]:
    """``if <test>: return <value>`` statements of the function's top level."""
    return [
        node
        for node in function.body
        if isinstance(node, ast.If) and len(node.body) == 1 and isinstance(node.body[0], ast.Return) and not node.orelse
    ]


def _choice(rng: np.random.Generator, items: Sequence[Any]) -> Any:
    return items[int(rng.integers(len(items)))]


_COMPARISON_SWAPS: dict[type, tuple[type, ...]] = {
    ast.Lt: (ast.LtE, ast.Gt),
    ast.LtE: (ast.Lt, ast.GtE),
    ast.Gt: (ast.GtE, ast.Lt),
    ast.GtE: (ast.Gt, ast.LtE),
}


class ProgramOperator:
    """
    The embedded operator: AST-level crossover and mutation, seeded from a library of hand-written functions.

    Crossover (on a copy of the first parent): a top-level guard clause of the second parent is inserted, one of
    the first parent's guard clauses is replaced, or a sub-expression is replaced by one of the second parent whose
    free names the first parent defines. Mutation: a numeric constant is scaled, a comparison is flipped, a guard
    clause (``if s.min_clearance < c: return a``) is added, or one is removed. Outputs are produced by
    ``ast.unparse`` of a well-formed tree, so they always parse; whether they pass validation is the gate's job.

    :param seed_dir: Folder of the seed library.
    :param max_tries: Attempts at an edit that changes the program before giving up on a call.
    """

    name = "program"

    def __init__(self, seed_dir: str | Path = DEFAULT_SEED_DIR, max_tries: int = 8) -> None:
        self.library = load_seed_library(seed_dir)
        self.max_tries = max_tries

    def seed(self, n: int, rng: np.random.Generator) -> list[OperatorResult]:
        """The library's programs in order, then mutants of them until there are ``n``."""
        results = []
        for i in range(n):
            name, source = self.library[i % len(self.library)]
            if i < len(self.library):
                results.append(OperatorResult(source, detail={"kind": "seed", "seed": name}))
            else:
                mutant = self.mutate(Parent(source), rng)
                results.append(OperatorResult(mutant.source, mutant.error, {**mutant.detail, "seed": name}))
        return results

    def crossover(self, first: Parent, second: Parent, rng: np.random.Generator) -> OperatorResult:
        """Combine clauses or sub-expressions of two parents."""
        for _ in range(self.max_tries):
            tree = _normalise(first.source)
            donor = _function(_normalise(second.source))
            function = _function(tree)
            kind = _choice(rng, ("insert-clause", "replace-clause", "subexpression"))
            guards = _guard_clauses(donor)
            available = _available_names(tree)
            if kind in ("insert-clause", "replace-clause"):
                guards = [g for g in guards if _free_names(g) <= available]
                if not guards:
                    continue
                clause = copy.deepcopy(_choice(rng, guards))
                own = _guard_clauses(function)
                if kind == "replace-clause" and own:
                    _replace(function, _choice(rng, own), clause)
                else:
                    # Insert before the last statement (the final return stays last).
                    position = int(rng.integers(0, len(function.body)))
                    function.body.insert(position, clause)
            else:
                targets = _numeric_expressions(function)
                donors = [e for e in _numeric_expressions(donor) if _free_names(e) <= available]
                if not targets or not donors:
                    continue
                _replace(function, _choice(rng, targets), copy.deepcopy(_choice(rng, donors)))
            source = _unparse(tree)
            if source != _unparse(_normalise(first.source)):
                return OperatorResult(source, detail={"kind": f"crossover:{kind}"})
        return OperatorResult(None, "no crossover changed the first parent", {"kind": "crossover"})

    def mutate(self, parent: Parent, rng: np.random.Generator, instruction: str | None = None) -> OperatorResult:
        """One small edit of constants, comparisons or guard clauses (``instruction`` is recorded only)."""
        original = _unparse(_normalise(parent.source))
        for _ in range(self.max_tries):
            tree = _normalise(parent.source)
            function = _function(tree)
            kind = _choice(rng, ("constant", "constant", "comparison", "add-guard", "remove-guard"))
            if kind == "constant":
                constants = [
                    n
                    for n in ast.walk(function)
                    if isinstance(n, ast.Constant) and type(n.value) in (int, float) and not self._is_range_bound(function, n)
                ]
                if not constants:
                    continue
                node = _choice(rng, constants)
                if node.value == 0:
                    node.value = round(float(rng.uniform(0.0, 0.5)), 3)
                else:
                    node.value = round(float(node.value) * float(np.exp(rng.normal(0.0, 0.3))), 4)
            elif kind == "comparison":
                comparisons = [(n, i) for n in ast.walk(function) if isinstance(n, ast.Compare) for i, op in enumerate(n.ops)]
                comparisons = [(n, i) for n, i in comparisons if type(n.ops[i]) in _COMPARISON_SWAPS]
                if not comparisons:
                    continue
                node, index = _choice(rng, comparisons)
                node.ops[index] = _choice(rng, _COMPARISON_SWAPS[type(node.ops[index])])()
            elif kind == "add-guard":
                threshold = round(float(rng.uniform(0.3, 4.0)), 3)
                value = round(float(rng.uniform(0.0, 0.4)), 3)
                guard = ast.parse(f"if s.min_clearance < {threshold}:\n    return {value}\n").body[0]
                position = int(rng.integers(0, len(function.body)))
                function.body.insert(position, guard)
            else:
                guards = _guard_clauses(function)
                returns_left = sum(1 for n in ast.walk(function) if isinstance(n, ast.Return)) - 1
                if not guards or returns_left < 1:
                    continue
                function.body.remove(_choice(rng, guards))
            source = _unparse(tree)
            if source != original:
                return OperatorResult(source, detail={"kind": f"mutation:{kind}", "instruction": instruction})
        return OperatorResult(None, "no mutation changed the parent", {"kind": "mutation", "instruction": instruction})

    @staticmethod
    def _is_range_bound(function: ast.FunctionDef, constant: ast.Constant) -> bool:
        # range() bounds are integers by contract; scaling one would make a float (a TypeError at run time).
        for node in ast.walk(function):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "range":
                if any(constant is a for arg in node.args for a in ast.walk(arg)):
                    return True
        return False
