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
from typing import Any, Protocol, TypeGuard, runtime_checkable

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


#: Smooth parametric families and a constant (issue 25): the tuner fits their module constants, the GA edits their
#: structure. ``LOW``/``HIGH``/``ALPHA`` are CVaR levels (tuned in [0.001, 1]), the others thresholds and widths.
#: The families start near the constant that wins on both worlds (α about 0.25; a sigmoid from 0.1 to 0.9 plays like
#: Ada's rule, which loses to it), so a few Optuna trials refine a good rule instead of leaving a bad one.
_SIGMOID = (
    "def risk_alpha(s):\n    z = max(-30.0, min(30.0, {z}))\n"
    "    return max(0.0, min(1.0, LOW + (HIGH - LOW) / (1.0 + math.exp(-z))))\n"
)
PARAMETRIC_SEEDS: tuple[tuple[str, str], ...] = (
    ("constant", "ALPHA = 0.25\n\ndef risk_alpha(s):\n    return max(0.001, min(1.0, ALPHA))\n"),
    (
        "sigmoid_clearance",
        "LOW = 0.1\nHIGH = 0.4\nMID = 4.0\nWIDTH = 1.5\n\n" + _SIGMOID.format(z="(min(s.min_clearance, 100.0) - MID) / WIDTH"),
    ),
    (
        "sigmoid_time_to_collision",
        "LOW = 0.1\nHIGH = 0.4\nMID = 4.0\nWIDTH = 1.5\n\n"
        + _SIGMOID.format(z="(min(s.ttc_robot, s.ttc_obstacle, 100.0) - MID) / WIDTH"),
    ),
    (
        "sigmoid_goal_distance",
        "LOW = 0.1\nHIGH = 0.4\nMID = 4.0\nWIDTH = 1.5\nGOAL = 8.0\n\n"
        + _SIGMOID.format(z="(min(s.min_clearance, 100.0) - MID) / WIDTH + max(0.0, GOAL - s.goal_distance) / GOAL"),
    ),
    (
        "sigmoid_speed",
        "LOW = 0.1\nHIGH = 0.4\nMID = 4.0\nSPEED = 1.0\n\n"
        + _SIGMOID.format(z="(min(s.min_clearance, 100.0) - MID * max(0.2, s.speed / SPEED)) / 1.5"),
    ),
    (
        "art_uncertainty",
        "LOW = 0.15\nHIGH = 0.6\nMID = 20.0\nWIDTH = 5.0\n\n" + _SIGMOID.format(z="(MID - s.uncertainty) / WIDTH"),
    ),
)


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


def _module_constants(tree: ast.Module) -> dict[str, ast.Assign]:
    """Top-level ``NAME = number`` statements."""
    return {
        statement.targets[0].id: statement
        for statement in tree.body
        if isinstance(statement, ast.Assign) and len(statement.targets) == 1 and isinstance(statement.targets[0], ast.Name)
    }


def _import_constants(tree: ast.Module, donor: dict[str, ast.Assign], needed: set[str]) -> None:
    """Copy the donor's module constants a borrowed clause needs and the receiver lacks (before the function)."""
    own = _module_constants(tree)
    missing = sorted(name for name in needed if name in donor and name not in own)
    position = next(i for i, node in enumerate(tree.body) if isinstance(node, ast.FunctionDef))
    for name in reversed(missing):
        tree.body.insert(position, copy.deepcopy(donor[name]))


def _defined_before(tree: ast.Module, function: ast.FunctionDef) -> list[set[str]]:
    """
    ``defined[p]``: names surely bound when top-level statement ``p`` of the function starts: the parameter,
    ``math``, the builtins, the module constants and what plain assignments before ``p`` bind (a loop or a branch
    may not run, so what they bind does not count). ``defined[len(body)]`` is the end.
    """
    names = {"s", "math", *ALLOWED_BUILTINS, *_module_constants(tree)}
    defined = [set(names)]
    for statement in function.body:
        if isinstance(statement, ast.Assign):
            for target in statement.targets:
                names |= {n.id for n in ast.walk(target) if isinstance(n, ast.Name)}
        defined.append(set(names))
    return defined


def _numeric_expressions_in(function: ast.FunctionDef, statement: ast.stmt) -> list[ast.expr]:
    """The swappable expressions of one top-level statement."""
    inside = {id(n) for n in ast.walk(statement)}
    return [e for e in _numeric_expressions(function) if id(e) in inside]


def _is_number_value(value: object) -> TypeGuard[int | float]:
    """An int or float constant (bool excluded)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_clamped(value: ast.expr) -> bool:
    if isinstance(value, ast.Constant) and _is_number_value(value.value):
        return 0.0 <= float(value.value) <= 1.0
    if isinstance(value, ast.Call) and isinstance(value.func, ast.Name) and value.func.id == "max" and len(value.args) == 2:
        inner = value.args[1]
        low = value.args[0]
        return (
            isinstance(low, ast.Constant)
            and _is_number_value(low.value)
            and 0.0 <= float(low.value) <= 1.0
            and isinstance(inner, ast.Call)
            and isinstance(inner.func, ast.Name)
            and inner.func.id == "min"
            and len(inner.args) == 2
            and isinstance(inner.args[0], ast.Constant)
            and inner.args[0].value == 1.0
        )
    return False


def _clamp_returns(function: ast.FunctionDef) -> None:
    """Wrap every return value not already in [0, 1] by construction in ``max(0.0, min(1.0, ...))``: an offspring
    that combines expressions of two parents (or adds a term) cannot leave the range and be discarded for it."""
    for node in ast.walk(function):
        if isinstance(node, ast.Return) and node.value is not None and not _is_clamped(node.value):
            upper = ast.Call(func=ast.Name("min", ast.Load()), args=[ast.Constant(1.0), node.value], keywords=[])
            node.value = ast.Call(func=ast.Name("max", ast.Load()), args=[ast.Constant(0.0), upper], keywords=[])


def _attributes(node: ast.AST) -> set[str]:
    return {n.attr for n in ast.walk(node) if isinstance(n, ast.Attribute)}


def _scaled(value: ast.expr | None, factor: float) -> ast.expr:
    """``value * factor`` (a constant folded), for a more cautious answer of a clause."""
    if isinstance(value, ast.Constant) and _is_number_value(value.value):
        return ast.Constant(round(float(value.value) * factor, 4))
    return ast.BinOp(left=value or ast.Constant(1.0), op=ast.Mult(), right=ast.Constant(factor))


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
    :param parametric: Put :data:`PARAMETRIC_SEEDS` (a constant, sigmoids of clearance, time to collision, goal
        distance, speed and ``U(s)``) and Ada's rule first in the library.
    """

    name = "program"

    def __init__(self, seed_dir: str | Path = DEFAULT_SEED_DIR, max_tries: int = 8, parametric: bool = False) -> None:
        library = load_seed_library(seed_dir)
        if parametric:  # the constant and the smooth families first, then the files (Ada's rule among them)
            ada = [entry for entry in library if entry[0] == "ada_distance"]
            library = [PARAMETRIC_SEEDS[0], *ada, *PARAMETRIC_SEEDS[1:], *[e for e in library if e not in ada]]
        self.library = library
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
            defined = _defined_before(tree, function)  # names surely bound before each top-level statement
            donor_constants = _module_constants(_normalise(second.source))
            if kind in ("insert-clause", "replace-clause"):
                if not guards:
                    continue
                clause = copy.deepcopy(_choice(rng, guards))
                needed = _free_names(clause)
                own = _guard_clauses(function)
                if kind == "replace-clause" and own:
                    target = _choice(rng, own)
                    position = function.body.index(target)
                    if not needed <= defined[position] | set(donor_constants):
                        continue
                    function.body[position] = clause
                else:
                    # Insert before the last statement (the final return stays last), where its names are bound.
                    positions = [p for p in range(len(function.body)) if needed <= defined[p] | set(donor_constants)]
                    if not positions:
                        continue
                    function.body.insert(_choice(rng, positions), clause)
            else:
                targets = [
                    (e, p) for p, statement in enumerate(function.body) for e in _numeric_expressions_in(function, statement)
                ]
                if not targets:
                    continue
                target, position = _choice(rng, targets)
                donors = [e for e in _numeric_expressions(donor) if _free_names(e) <= defined[position] | set(donor_constants)]
                if not donors:
                    continue
                replacement = copy.deepcopy(_choice(rng, donors))
                needed = _free_names(replacement)
                _replace(function, target, replacement)
            _import_constants(tree, donor_constants, needed)
            _clamp_returns(function)
            source = _unparse(tree)
            if source != _unparse(_normalise(first.source)):
                return OperatorResult(source, detail={"kind": f"crossover:{kind}"})
        return OperatorResult(None, "no crossover changed the first parent", {"kind": "crossover"})

    def _directed(self, tree: ast.Module, function: ast.FunctionDef, instruction: str, rng: np.random.Generator) -> str | None:
        """Apply an instruction as an edit of the clause it names; the kind of edit, or ``None`` if unknown."""
        text = instruction.lower()
        r = lambda low, high, digits=3: round(float(rng.uniform(low, high)), digits)  # noqa: E731
        if "head-on" in text or "head on" in text:
            clauses = [g for g in _guard_clauses(function) if {"vx", "vy"} & _attributes(g.test)]
            if clauses and rng.random() < 0.5:  # the program has a head-on clause: make its answer more cautious
                clause = _choice(rng, clauses)
                clause.body[0] = ast.Return(_scaled(clause.body[0].value, r(0.3, 0.8)))
                return "head-on:more-cautious-clause"
            guard = (
                f"if any(r.x > 0.0 and abs(r.y) < {r(1.5, 4.0)} and r.vx - s.vx < -{r(0.3, 2.0)} "
                f"and r.clearance < {r(4.0, 12.0)} for r in s.robots):\n    return {r(0.0, 0.3)}\n"
            )
            function.body.insert(0, ast.parse(guard).body[0])
            return "head-on:new-clause"
        if "less cautious" in text or "moving away" in text:
            if rng.random() < 0.5:
                guard = f"if s.min_clearance > {r(5.0, 15.0)}:\n    return 1.0\n"
            else:
                guard = (
                    "if all(r.x * (r.vx - s.vx) + r.y * (r.vy - s.vy) > 0.0 for r in s.robots) and "
                    f"min([o.clearance for o in s.obstacles], default=100.0) > {r(3.0, 10.0)}:\n    return {r(0.7, 1.0)}\n"
                )
            function.body.insert(0, ast.parse(guard).body[0])
            return "relax-when-clear"
        if "goal" in text:
            final = function.body[-1]
            if not isinstance(final, ast.Return) or final.value is None:
                return None
            boost = ast.parse(f"{r(0.1, 0.5)} * max(0.0, 1.0 - s.goal_distance / {r(5.0, 15.0)})", mode="eval").body
            total = ast.BinOp(left=final.value, op=ast.Add(), right=boost)
            upper = ast.Call(func=ast.Name("min", ast.Load()), args=[ast.Constant(1.0), total], keywords=[])
            final.value = ast.Call(func=ast.Name("max", ast.Load()), args=[ast.Constant(0.0), upper], keywords=[])
            return "goal-decay"
        if "time to collision" in text:
            uses = [n for n in ast.walk(function) if isinstance(n, ast.Attribute) and n.attr == "min_clearance"]
            if uses:
                ttc = f"(min(s.ttc_robot, s.ttc_obstacle, 100.0) * {r(1.0, 3.0)})"
                for node in uses:
                    _replace(function, node, ast.parse(ttc, mode="eval").body)
                return "ttc-for-distance"
            guard = f"if min(s.ttc_robot, s.ttc_obstacle) < {r(1.0, 5.0)}:\n    return {r(0.0, 0.4)}\n"
            function.body.insert(0, ast.parse(guard).body[0])
            return "ttc-clause"
        if "imminent" in text or "alpha = 0" in text:
            guard = f"if min(s.ttc_robot, s.ttc_obstacle) < {r(0.5, 3.0)}:\n    return 0.0\n"
            function.body.insert(0, ast.parse(guard).body[0])
            return "imminent-zero"
        if "predict" in text:
            guard = (
                f"if min((math.hypot(r.x + (r.vx - s.vx) * {r(1.0, 4.0)}, r.y + (r.vy - s.vy) * {r(1.0, 4.0)}) "
                f"- 2 * s.robot_radius for r in s.robots), default=100.0) < {r(0.5, 3.0)}:\n    return {r(0.0, 0.3)}\n"
            )
            function.body.insert(0, ast.parse(guard).body[0])
            return "predicted-gap"
        return None

    def mutate(self, parent: Parent, rng: np.random.Generator, instruction: str | None = None) -> OperatorResult:
        """
        One edit. With an instruction the operator knows (:data:`DEFAULT_INSTRUCTIONS`), the edit is the one it
        asks for (a head-on clause made more cautious or added, a relaxing clause when clear, a goal-distance decay
        on the final return, time to collision in place of the clearance, alpha = 0 when contact is imminent, a
        predicted-gap clause); otherwise a blind edit of constants, comparisons or guard clauses.
        """
        original = _unparse(_normalise(parent.source))
        if instruction is not None:
            for _ in range(self.max_tries):
                tree = _normalise(parent.source)
                function = _function(tree)
                kind = self._directed(tree, function, instruction, rng)
                if kind is None:
                    break
                _clamp_returns(function)
                source = _unparse(tree)
                if source != original:
                    detail = {"kind": f"mutation:{kind}", "instruction": instruction, "instruction_applied": True}
                    return OperatorResult(source, detail=detail)
        for _ in range(self.max_tries):
            tree = _normalise(parent.source)
            function = _function(tree)
            kind = _choice(rng, ("constant", "constant", "comparison", "add-guard", "remove-guard"))
            if kind == "constant":
                constants = [
                    n
                    for n in ast.walk(function)
                    if isinstance(n, ast.Constant) and _is_number_value(n.value) and not self._is_range_bound(function, n)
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
            _clamp_returns(function)
            source = _unparse(tree)
            if source != original:
                detail = {"kind": f"mutation:{kind}", "instruction": instruction, "instruction_applied": False}
                return OperatorResult(source, detail=detail)
        return OperatorResult(None, "no mutation changed the parent", {"kind": "mutation", "instruction": instruction})

    @staticmethod
    def _is_range_bound(function: ast.FunctionDef, constant: ast.Constant) -> bool:
        # range() bounds are integers by contract; scaling one would make a float (a TypeError at run time).
        for node in ast.walk(function):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "range":
                if any(constant is a for arg in node.args for a in ast.walk(arg)):
                    return True
        return False
