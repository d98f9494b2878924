"""The two in-process layers of the program sandbox, and the child-process test runner.

An evolved individual is Python source defining ``def risk_alpha(s) -> float`` over a :class:`guider_envs.Situation`.
This module holds everything that judges and runs such a program without trusting it:

1. **Our static rules** (:func:`check_static`, on the parsed AST): an allow-list of syntax. No imports, no ``while``,
   no nested functions/lambdas/classes, no ``try``/``with``/``global``, no names or attributes starting with ``_``,
   no ``exec``/``eval``/``open``/``getattr``/``globals`` (only the allow-listed builtins and ``math`` are visible),
   attribute access only to the allow-listed ``math`` members and the fields of the situation views, ``range`` only
   with small constant (or ``len(...)``) bounds, no sequence repetition of literals, no large constant exponents,
   no bit shifts, no calls of anything but the allow-listed builtins and ``math`` functions, exactly one
   ``risk_alpha`` with exactly one positional parameter. A rule that fails is named in the result.
2. **RestrictedPython** (:func:`compile_program`): compiles the same source into code whose attribute reads,
   subscripts, iterations and in-place operators call our guards (``_getattr_`` checks the *type* of the object at
   run time: only ``math`` and ``Situation``/``ObstacleView``/``RobotView``, only the listed names), with a private
   ``__builtins__`` that holds only the allowed builtins. This is also how a validated program runs at deployment.
3. **Child-process limits** (``python -I restricted.py`` run by :mod:`sb3_guider.evolution.validation`): the unit
   tests on random situations run in a fresh interpreter with ``RLIMIT_CPU``, ``RLIMIT_AS`` and ``RLIMIT_FSIZE = 0``,
   under a wall-time limit enforced (with a kill) by the parent. Only these limits stop what is legal syntax but
   costly: ``10 ** 10 ** 9``, ``x * 10 ** 9`` on a list held in a variable, deeply nested loops over ``range(256)``.

This file is also the child's script, so it imports nothing from ``sb3_guider`` (whose ``__init__`` loads torch):
only the standard library, RestrictedPython and ``guider_envs.observation`` (numpy).
"""

from __future__ import annotations

import ast
import json
import math
import operator
import sys
import time
import types
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from RestrictedPython import compile_restricted_exec
from RestrictedPython.Guards import guarded_iter_unpack_sequence, guarded_unpack_sequence

from guider_envs.observation import ObstacleView, RobotView, Situation, decode_situation

#: Name of the function every program defines.
FUNCTION_NAME = "risk_alpha"
#: Builtins a program may call (pure, cheap, no introspection).
ALLOWED_BUILTINS: dict[str, Any] = {
    "abs": abs,
    "all": all,
    "any": any,
    "bool": bool,
    "enumerate": enumerate,
    "float": float,
    "int": int,
    "len": len,
    "list": list,
    "max": max,
    "min": min,
    "range": range,
    "reversed": reversed,
    "round": round,
    "sorted": sorted,
    "sum": sum,
    "tuple": tuple,
    "zip": zip,
}
#: Names that are never allowed; listed so the result names the rule (they would also be unknown names).
FORBIDDEN_NAMES = frozenset(
    {
        "__import__",
        "breakpoint",
        "compile",
        "delattr",
        "dir",
        "eval",
        "exec",
        "exit",
        "getattr",
        "globals",
        "hasattr",
        "help",
        "input",
        "locals",
        "memoryview",
        "object",
        "open",
        "print",
        "quit",
        "setattr",
        "super",
        "type",
        "vars",
    }
)
#: ``math`` members a program may use (no ``factorial``/``comb``/``perm``/``prod``: CPU bombs on big integers).
MATH_NAMES = frozenset(
    {
        "acos",
        "asin",
        "atan",
        "atan2",
        "ceil",
        "copysign",
        "cos",
        "cosh",
        "degrees",
        "e",
        "exp",
        "expm1",
        "fabs",
        "floor",
        "fmod",
        "hypot",
        "inf",
        "isclose",
        "isfinite",
        "isinf",
        "isnan",
        "log",
        "log10",
        "log1p",
        "log2",
        "pi",
        "radians",
        "sin",
        "sinh",
        "sqrt",
        "tan",
        "tanh",
        "tau",
    }
)


@dataclass(frozen=True)
class RichSituation(Situation):
    """
    A :class:`~guider_envs.Situation` with what else a deployed robot has (every field defaults, so old programs and
    old constructors keep working; programs that read none of these get the plain view at deployment).

    :param uncertainty: ``U(s)`` of GUIDER Eq. 2 from the Phase-1 network's risk-neutral quantiles (the largest
        gap over actions between the mean of the top and bottom 10 % of the quantiles), in return units.
    :param quantile_spread: The same gap for the action with the highest mean (the spread of what the robot is
        about to do), in return units.
    :param water_speed: The robot's speed through the water (m/s, ``[0, max_speed]``): dead-reckoned from the
        commanded accelerations, started from the forward ground speed at the episode's first observation.
    :param current_x: Local current estimate, robot frame: ground velocity minus ``(water_speed, 0)`` (m/s).
    :param current_y: Its lateral part.
    :param current_speed: Its magnitude.
    :param ttc_robot: Time (s) until the nearest-in-time perceived robot would touch this one at constant velocities
        (0 at contact, ``inf`` when none approaches).
    :param ttc_obstacle: The same for static obstacles.
    """

    uncertainty: float = 0.0
    quantile_spread: float = 0.0
    water_speed: float = 0.0
    current_x: float = 0.0
    current_y: float = 0.0
    current_speed: float = 0.0
    ttc_robot: float = math.inf
    ttc_obstacle: float = math.inf


#: Fields of :class:`RichSituation` beyond the plain view; those that need the network's quantiles.
RICH_FIELDS = frozenset(f.name for f in fields(RichSituation)) - frozenset(f.name for f in fields(Situation))
QUANTILE_FIELDS = frozenset({"uncertainty", "quantile_spread"})

_VIEW_TYPES = (Situation, RichSituation, ObstacleView, RobotView)
#: Attributes a program may read on the situation and its views.
VIEW_ATTRIBUTES = frozenset({f.name for t in _VIEW_TYPES for f in fields(t)} | {"min_clearance"})
#: Largest constant bound of ``range`` (and of iteration counts written as constants).
MAX_RANGE = 256
#: Largest constant exponent of ``**``.
MAX_EXPONENT = 16
#: Size limits of a program.
MAX_SOURCE_CHARS = 20_000
MAX_NODES = 4_000
#: Deepest nesting of the syntax tree (module = depth 1). Every later layer (our visitor, RestrictedPython's
#: transformer, the compiler, ``ast.unparse``) recurses over the tree, so a sum of 300 terms or 300 nested unary
#: minus signs would raise ``RecursionError`` there; the depth is measured iteratively first. The seed library and
#: the LLM's programs stay below 25.
MAX_DEPTH = 60

_STATEMENTS = (ast.Assign, ast.AugAssign, ast.If, ast.For, ast.Return, ast.Break, ast.Continue, ast.Pass, ast.Expr)
_EXPRESSIONS = (
    ast.BoolOp,
    ast.BinOp,
    ast.UnaryOp,
    ast.Compare,
    ast.IfExp,
    ast.Call,
    ast.Constant,
    ast.Name,
    ast.Attribute,
    ast.Subscript,
    ast.Tuple,
    ast.List,
    ast.ListComp,
    ast.GeneratorExp,
    ast.Slice,
)
_HELPERS = (
    ast.Load,
    ast.Store,
    ast.comprehension,
    ast.keyword,
    ast.arguments,
    ast.arg,
    ast.boolop,
    ast.cmpop,
    ast.unaryop,
    ast.Add,
    ast.Sub,
    ast.Mult,
    ast.Div,
    ast.FloorDiv,
    ast.Mod,
    ast.Pow,
)
#: Statement types named by a rule of their own (anything else not allowed gets "syntax-not-allowed").
_NAMED_RULES: dict[type, str] = {
    ast.Import: "import",
    ast.ImportFrom: "import",
    ast.While: "while",
    ast.Lambda: "nested-function",
    ast.FunctionDef: "nested-function",
    ast.AsyncFunctionDef: "nested-function",
    ast.ClassDef: "nested-function",
    ast.Global: "global",
    ast.Nonlocal: "global",
}
_KEYWORDS = {"min": {"default"}, "max": {"default"}, "sorted": {"reverse"}, "round": {"ndigits"}}


class ProgramRejected(Exception):
    """A program broke a rule; ``rule`` names it, the message says where."""

    def __init__(self, rule: str, message: str) -> None:
        super().__init__(f"{rule}: {message}")
        self.rule = rule
        self.message = message


def _fail(rule: str, node: ast.AST | None, message: str) -> ProgramRejected:
    line = getattr(node, "lineno", None)
    return ProgramRejected(rule, f"line {line}: {message}" if line is not None else message)


def parse_program(source: str) -> ast.Module:
    """
    Parse a program, or raise :class:`ProgramRejected` with rule ``syntax``/``too-large``.

    :param source: The program text.
    """
    if not isinstance(source, str):
        raise ProgramRejected("syntax", f"a program is a str, got {type(source).__name__}")
    if len(source) > MAX_SOURCE_CHARS:
        raise ProgramRejected("too-large", f"{len(source)} characters (at most {MAX_SOURCE_CHARS})")
    try:
        tree = ast.parse(source, mode="exec")
    except (SyntaxError, ValueError) as error:  # ValueError: null bytes
        raise ProgramRejected("syntax", str(error)) from error
    except (RecursionError, MemoryError) as error:  # the parser's own recursion on extreme nesting
        raise ProgramRejected("too-deep", f"the parser gave up ({type(error).__name__})") from error
    depth = syntax_depth(tree)
    if depth > MAX_DEPTH:
        raise ProgramRejected("too-deep", f"the syntax tree is {depth} levels deep (at most {MAX_DEPTH})")
    return tree


def syntax_depth(tree: ast.AST) -> int:
    """
    Depth of a syntax tree, measured without recursion (so it works on trees too deep for any visitor).

    :param tree: The parsed program.
    """
    deepest, stack = 0, [(tree, 1)]
    while stack:
        node, depth = stack.pop()
        deepest = max(deepest, depth)
        stack.extend((child, depth + 1) for child in ast.iter_child_nodes(node))
    return deepest


def _is_docstring(node: ast.stmt) -> bool:
    return isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)


def _is_number(node: ast.expr) -> bool:
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.USub, ast.UAdd)):
        node = node.operand
    return isinstance(node, ast.Constant) and type(node.value) in (int, float)


def _check_range_argument(node: ast.expr) -> None:
    if isinstance(node, ast.Constant) and type(node.value) is int:
        if abs(node.value) > MAX_RANGE:
            raise _fail("unbounded-range", node, f"range bound {node.value} exceeds {MAX_RANGE}")
        return
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub) and isinstance(node.operand, ast.Constant):
        _check_range_argument(node.operand)
        return
    if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "len":
        return  # the length of a perceived list (or of any finite value) is bounded by what exists
    raise _fail("unbounded-range", node, "range() takes integer constants or len(...) only")


class _StaticChecker(ast.NodeVisitor):
    def __init__(self, parameter: str, known: set[str]) -> None:
        self.parameter = parameter
        self.known = known  # names a load may refer to

    def generic_visit(self, node: ast.AST) -> None:
        if type(node) in _NAMED_RULES:
            raise _fail(_NAMED_RULES[type(node)], node, f"{type(node).__name__} is not allowed")
        if not isinstance(node, (*_STATEMENTS, *_EXPRESSIONS, *_HELPERS)):
            raise _fail("syntax-not-allowed", node, f"{type(node).__name__} is not allowed")
        super().generic_visit(node)

    def visit_Expr(self, node: ast.Expr) -> None:
        # A bare expression does nothing but can run a call; only docstrings are kept.
        if not _is_docstring(node):
            raise _fail("syntax-not-allowed", node, "expression statements are not allowed (only a docstring)")

    def visit_Constant(self, node: ast.Constant) -> None:
        if type(node.value) not in (int, float, bool, type(None)):
            raise _fail("constant", node, f"constants of type {type(node.value).__name__} are not allowed")

    def visit_Name(self, node: ast.Name) -> None:
        name = node.id
        if name.startswith("_"):
            raise _fail("dunder", node, f"name {name!r} starts with '_'")
        if name in FORBIDDEN_NAMES:
            raise _fail("forbidden-name", node, f"{name!r} is not available")
        if isinstance(node.ctx, ast.Store):
            if name in ALLOWED_BUILTINS or name in ("math", FUNCTION_NAME):
                raise _fail("shadowing", node, f"assigning to {name!r} is not allowed")
        elif name not in self.known:
            rule = "recursion" if name == FUNCTION_NAME else "unknown-name"
            raise _fail(rule, node, f"{name!r} is neither the parameter, a local, math nor an allowed builtin")

    def visit_Attribute(self, node: ast.Attribute) -> None:
        if node.attr.startswith("_"):
            raise _fail("dunder", node, f"attribute {node.attr!r} starts with '_'")
        if not isinstance(node.ctx, ast.Load):
            raise _fail("attribute", node, "attributes cannot be assigned")
        if isinstance(node.value, ast.Name) and node.value.id == "math":
            if node.attr not in MATH_NAMES:
                raise _fail("attribute", node, f"math.{node.attr} is not allowed")
        elif node.attr not in VIEW_ATTRIBUTES:
            raise _fail("attribute", node, f"attribute {node.attr!r} is not a field of the situation views")
        self.visit(node.value)

    def visit_Call(self, node: ast.Call) -> None:
        func = node.func
        if isinstance(func, ast.Name):
            self.visit(func)
            if func.id not in ALLOWED_BUILTINS:
                raise _fail("call", node, f"{func.id!r} cannot be called")
            name = func.id
        elif isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name) and func.value.id == "math":
            self.visit(func)
            name = f"math.{func.attr}"
        else:
            raise _fail("call", node, "only allowed builtins and math functions can be called")
        for keyword in node.keywords:
            if keyword.arg is None or keyword.arg not in _KEYWORDS.get(name, set()):
                raise _fail("call", node, f"keyword {keyword.arg!r} is not allowed in {name}()")
            self.visit(keyword.value)
        if any(isinstance(a, ast.Starred) for a in node.args):
            raise _fail("syntax-not-allowed", node, "*args is not allowed")
        if name == "range":
            if not 1 <= len(node.args) <= 3:
                raise _fail("unbounded-range", node, "range() takes 1 to 3 arguments")
            for argument in node.args:
                _check_range_argument(argument)
        for argument in node.args:
            self.visit(argument)

    def visit_BinOp(self, node: ast.BinOp) -> None:
        if isinstance(node.op, ast.Mult) and any(
            isinstance(side, (ast.List, ast.Tuple, ast.ListComp)) for side in (node.left, node.right)
        ):
            raise _fail("sequence-repetition", node, "repeating a sequence literal is not allowed")
        if isinstance(node.op, ast.Pow):
            exponent = node.right.operand if isinstance(node.right, ast.UnaryOp) else node.right
            if isinstance(exponent, ast.Constant) and isinstance(exponent.value, (int, float)):
                if abs(exponent.value) > MAX_EXPONENT:
                    raise _fail("power", node, f"constant exponent {exponent.value} exceeds {MAX_EXPONENT}")
            elif isinstance(exponent, ast.BinOp) and isinstance(exponent.op, ast.Pow):
                raise _fail("power", node, "towers of powers are not allowed")
        self.generic_visit(node)

    def visit_Subscript(self, node: ast.Subscript) -> None:
        if isinstance(node.ctx, ast.Del):
            raise _fail("syntax-not-allowed", node, "del is not allowed")
        self.generic_visit(node)


def _stored_names(function: ast.FunctionDef) -> set[str]:
    return {n.id for n in ast.walk(function) if isinstance(n, ast.Name) and isinstance(n.ctx, ast.Store)}


def _check_signature(function: ast.FunctionDef) -> str:
    args = function.args
    positional = [*args.posonlyargs, *args.args]
    if len(positional) != 1 or args.vararg or args.kwarg or args.kwonlyargs or args.defaults:
        raise _fail("signature", function, f"{FUNCTION_NAME} must take exactly one positional parameter (the situation)")
    if function.decorator_list:
        raise _fail("signature", function, "decorators are not allowed")
    if positional[0].annotation is not None:
        raise _fail("signature", function, "the parameter takes no annotation")
    returns = function.returns
    if returns is not None and not (isinstance(returns, ast.Name) and returns.id == "float"):
        raise _fail("signature", function, "the only return annotation allowed is 'float'")
    if not any(isinstance(n, ast.Return) and n.value is not None for n in ast.walk(function)):
        raise _fail("signature", function, f"{FUNCTION_NAME} never returns a value")
    return positional[0].arg


def check_static(source: str) -> ast.Module:
    """
    Apply our static rules (layer 1) and return the parsed module.

    :param source: The program text.
    :raises ProgramRejected: the first rule broken (``syntax``, ``import``, ``while``, ``dunder``, ...).
    """
    tree = parse_program(source)
    if sum(1 for _ in ast.walk(tree)) > MAX_NODES:
        raise ProgramRejected("too-large", f"more than {MAX_NODES} syntax nodes")
    functions: list[ast.FunctionDef] = []
    constants: set[str] = set()
    for index, statement in enumerate(tree.body):
        if isinstance(statement, (ast.Import, ast.ImportFrom)):
            raise _fail("import", statement, "import statements are not allowed (math is provided)")
        if isinstance(statement, ast.FunctionDef):
            if statement.name != FUNCTION_NAME:
                raise _fail("signature", statement, f"the only function allowed is {FUNCTION_NAME}, got {statement.name!r}")
            functions.append(statement)
        elif index == 0 and _is_docstring(statement):
            continue
        elif (
            isinstance(statement, ast.Assign)
            and len(statement.targets) == 1
            and isinstance(statement.targets[0], ast.Name)
            and _is_number(statement.value)
        ):
            name = statement.targets[0].id
            if name.startswith("_") or name in ALLOWED_BUILTINS or name in FORBIDDEN_NAMES or name in ("math", FUNCTION_NAME):
                raise _fail("shadowing", statement, f"module constant {name!r} is not allowed")
            constants.add(name)  # top-level numeric constants (THRESHOLD = 10.0) read by the function
        else:
            rule = _NAMED_RULES.get(type(statement), "module-statement")
            raise _fail(rule, statement, "module level holds only the function, a docstring and numeric constants")
    if len(functions) != 1:
        raise ProgramRejected("signature", f"expected exactly one 'def {FUNCTION_NAME}(s)', found {len(functions)}")
    function = functions[0]
    parameter = _check_signature(function)
    known = {parameter, "math", *ALLOWED_BUILTINS, *constants, *_stored_names(function)}
    checker = _StaticChecker(parameter, known)
    body = function.body[1:] if _is_docstring(function.body[0]) else function.body
    for statement in body:
        checker.visit(statement)
    if function.returns is not None:
        checker.visit(function.returns)
    return tree


def program_fields(source: str) -> frozenset[str]:
    """
    The view attributes a (statically valid) program reads: it reads no other, since attribute access is only
    written out (no ``getattr``). Tells the deployment whether the program needs :class:`RichSituation` views and
    the network's quantiles.

    :param source: The program text.
    """
    tree = parse_program(source)
    return frozenset(n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and n.attr in VIEW_ATTRIBUTES)


# ---------------------------------------------------------------------------------------------- run-time guards


def _guarded_getattr(obj: Any, name: str, *default: Any) -> Any:
    # RestrictedPython routes every attribute read here; the type test is what stops an escape the AST rules missed.
    if obj is math and name in MATH_NAMES:
        return getattr(math, name)
    if type(obj) in _VIEW_TYPES and name in VIEW_ATTRIBUTES:
        return getattr(obj, name)
    raise AttributeError(f"attribute {name!r} of {type(obj).__name__} is not available to risk programs")


_ITERABLE_TYPES = (tuple, list, range, enumerate, zip, reversed, types.GeneratorType)
_SUBSCRIPTABLE_TYPES = (tuple, list)


def _guarded_getiter(obj: Any) -> Any:
    if not isinstance(obj, _ITERABLE_TYPES) and not type(obj).__name__.endswith("_iterator"):
        raise TypeError(f"iterating over {type(obj).__name__} is not allowed")
    return iter(obj)


def _guarded_getitem(obj: Any, key: Any) -> Any:
    if type(obj) not in _SUBSCRIPTABLE_TYPES or not isinstance(key, (int, slice)):
        raise TypeError(f"indexing {type(obj).__name__} with {type(key).__name__} is not allowed")
    return obj[key]


def _guarded_write(obj: Any) -> Any:
    if type(obj) is not list:
        raise TypeError(f"writing into {type(obj).__name__} is not allowed")
    return obj


_INPLACE: dict[str, Callable[[Any, Any], Any]] = {
    "+=": operator.add,
    "-=": operator.sub,
    "*=": operator.mul,
    "/=": operator.truediv,
    "//=": operator.floordiv,
    "%=": operator.mod,
    "**=": operator.pow,
}


def _guarded_inplace(op: str, left: Any, right: Any) -> Any:
    if op not in _INPLACE or not all(type(v) in (int, float, bool) for v in (left, right)):
        raise TypeError(f"in-place {op} on {type(left).__name__} and {type(right).__name__} is not allowed")
    return _INPLACE[op](left, right)


def restricted_globals() -> dict[str, Any]:
    """A fresh global namespace for a restricted program: ``math``, the allowed builtins and the guards."""
    return {
        "__builtins__": dict(ALLOWED_BUILTINS),
        "__name__": "risk_program",
        "math": math,
        "_getattr_": _guarded_getattr,
        "_getitem_": _guarded_getitem,
        "_getiter_": _guarded_getiter,
        "_write_": _guarded_write,
        "_inplacevar_": _guarded_inplace,
        "_iter_unpack_sequence_": guarded_iter_unpack_sequence,
        "_unpack_sequence_": guarded_unpack_sequence,
    }


def compile_program(source: str, filename: str = "<risk_alpha>") -> Callable[[Situation], float]:
    """
    Check the static rules, compile with RestrictedPython and return the guarded ``risk_alpha``.

    Defining the function runs only the module body our rules allow (the def, a docstring, numeric constants).
    This does not run the unit tests: use :func:`sb3_guider.evolution.validation.validate_program` first.

    :param source: The program text.
    :param filename: Name shown in tracebacks.
    :raises ProgramRejected: a static rule (layer 1) or RestrictedPython (layer 2, rule ``restricted``) refused it.
    """
    check_static(source)
    result = compile_restricted_exec(source, filename=filename)
    if result.errors or result.code is None:
        raise ProgramRejected("restricted", "; ".join(result.errors) or "RestrictedPython produced no code")
    namespace = restricted_globals()
    exec(result.code, namespace)  # only a def and constants: the static rules allow nothing else at module level
    function = namespace.get(FUNCTION_NAME)
    if not callable(function):
        raise ProgramRejected("signature", f"the program defines no function {FUNCTION_NAME!r}")
    return function


# ------------------------------------------------------------------------------------------- test situations


#: The range of every field the worlds can produce, which the unit tests cover to the edges: goals up to 150 m (the
#: 50 m map's diagonal is 70.7 m, but currents carry robots off the map: 100.4 m was measured with random actions in
#: 96 Maritime episodes of 12 robots), own and other robots' ground speeds up to 25 m/s (the steering limit plus a
#: strong superposition of vortex currents, edge speeds up to 10 m/s each; 7.75 m/s was measured), up to 5 + 5 perceived
#: objects anywhere from contact to the 15 m sensor edge, ``U(s)`` and the spread in return units (goal +50,
#: collision -100: gaps up to a few hundred).
WORLD_RANGES: dict[str, tuple[float, float]] = {
    "goal_distance": (0.0, 150.0),
    "speed": (0.0, 25.0),
    "other_speed": (0.0, 25.0),
    "object_distance": (1.6, 15.0),
    "uncertainty": (0.0, 400.0),
    "quantile_spread": (0.0, 400.0),
    "water_speed": (0.0, 2.0),
}


def time_to_contact(px: float, py: float, vx: float, vy: float, radius: float) -> float:
    """
    Earliest ``t >= 0`` with ``|p + v t| <= radius`` (0 if already inside, ``inf`` if never).

    :param px: Relative position (m).
    :param py: Its lateral part.
    :param vx: Relative velocity (m/s).
    :param vy: Its lateral part.
    :param radius: Contact distance between the centres (m).
    """
    c = px * px + py * py - radius * radius
    if c <= 0.0:
        return 0.0
    a = vx * vx + vy * vy
    b = 2.0 * (px * vx + py * vy)
    if a <= 1e-12 or b >= 0.0:
        return math.inf
    disc = b * b - 4.0 * a * c
    if disc < 0.0:
        return math.inf
    return max(0.0, (-b - math.sqrt(disc)) / (2.0 * a))


def quantile_statistics(quantiles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """
    ``uncertainty`` and ``quantile_spread`` of :class:`RichSituation` from risk-neutral quantiles on the sorted
    midpoint grid, for one slot or a batch at once (the same values either way).

    :param quantiles: ``(..., n_tau, n_actions)``
    :return: ``U(s)`` and the spread, each of shape ``(...)``
    """
    q = np.sort(np.asarray(quantiles, dtype=float), axis=-2)  # (..., n_tau, n_actions)
    m = max(1, math.floor(0.1 * q.shape[-2] + 1e-9))
    gaps = q[..., -m:, :].mean(axis=-2) - q[..., :m, :].mean(axis=-2)  # (..., n_actions)
    best = np.argmax(q.mean(axis=-2), axis=-1)  # (...)
    return gaps.max(axis=-1), np.take_along_axis(gaps, best[..., None], axis=-1)[..., 0]


def enrich_situation(
    base: Situation,
    quantiles: np.ndarray | None = None,
    water_speed: float | None = None,
    uncertainty: float | None = None,
    quantile_spread: float | None = None,
) -> RichSituation:
    """
    The :class:`RichSituation` of a plain view.

    :param base: The decoded situation.
    :param quantiles: Risk-neutral quantiles ``(n_tau, n_actions)`` on the sorted midpoint grid (gives
        ``uncertainty`` and ``quantile_spread``), or ``None``.
    :param water_speed: The robot's speed through the water; ``None``: the forward ground speed, clipped at 0.
    :param uncertainty: Given directly (tests), instead of from ``quantiles``.
    :param quantile_spread: Given directly (tests).
    """
    if quantiles is not None:
        uncertainties, spreads = quantile_statistics(quantiles)
        uncertainty, quantile_spread = float(uncertainties), float(spreads)
    u = max(0.0, base.vx) if water_speed is None else float(water_speed)
    cx, cy = base.vx - u, base.vy
    r = base.robot_radius
    ttc_robot = min((time_to_contact(o.x, o.y, o.vx - base.vx, o.vy - base.vy, 2 * r) for o in base.robots), default=math.inf)
    ttc_obstacle = min((time_to_contact(o.x, o.y, -base.vx, -base.vy, o.radius + r) for o in base.obstacles), default=math.inf)
    values = {f.name: getattr(base, f.name) for f in fields(Situation)}
    return RichSituation(
        **values,
        uncertainty=float(uncertainty or 0.0),
        quantile_spread=float(quantile_spread or 0.0),
        water_speed=u,
        current_x=cx,
        current_y=cy,
        current_speed=math.hypot(cx, cy),
        ttc_robot=ttc_robot,
        ttc_obstacle=ttc_obstacle,
    )


def random_situations(n: int, seed: int) -> list[RichSituation]:
    """
    Unit-test situations: the edges of every field's range (:data:`WORLD_RANGES`), the most crowded scenes, and
    random ones drawn over the full ranges.

    Edges: nothing perceived (``min_clearance`` +inf), contact, goal reached, standing still, goals at 0, 60, 61, 65,
    70.7, 72, 100 and 150 m, own and other speeds at 0, 2, 3, 3.05, 5, 12 and 25 m/s, 5 obstacles and 5 robots all at contact
    distance and head-on at top speed, ``U(s)`` and spread at 0 and at their maximum. Random ones: 0 to 5 obstacles
    and robots inside the sensor, goals uniform over the map's range, speeds half uniform in [0, 3] m/s and half
    log-uniform up to the maximum, network fields uniform over their ranges.

    :param n: Number of random situations (after the edge cases).
    :param seed: Seed of ``numpy.random.default_rng``.
    """
    rng = np.random.default_rng(seed)
    goal_max = WORLD_RANGES["goal_distance"][1]
    speed_max = WORLD_RANGES["speed"][1]
    other_max = WORLD_RANGES["other_speed"][1]
    net_max = WORLD_RANGES["uncertainty"][1]

    def draw_speed(top: float) -> float:
        if rng.random() < 0.5:
            return float(rng.uniform(0.0, 3.0))
        return float(math.exp(rng.uniform(math.log(0.05), math.log(top))))

    def observation(
        n_obstacles: int,
        n_robots: int,
        goal: float,
        speed: float,
        near: float,
        far: float = 15.0,
        other: float | None = None,
        head_on: bool = False,
    ) -> np.ndarray:
        obs = np.zeros(39)
        angle = rng.uniform(-math.pi, math.pi)
        obs[0:2] = goal * math.cos(angle), goal * math.sin(angle)
        heading = 0.0 if head_on else rng.uniform(-math.pi, math.pi)
        obs[2:4] = speed * math.cos(heading), speed * math.sin(heading)
        distances = np.sort(rng.uniform(near, far, size=n_obstacles + n_robots))
        for i in range(n_obstacles):
            a = rng.uniform(-math.pi, math.pi)
            obs[4 + 3 * i : 7 + 3 * i] = distances[i] * math.cos(a), distances[i] * math.sin(a), 1.0
        for j in range(n_robots):
            a = 0.1 * j if head_on else rng.uniform(-math.pi, math.pi)
            d = distances[n_obstacles + j]
            v = rng.uniform(0.0, 3.0) if other is None else other
            b = a + math.pi if head_on else rng.uniform(-math.pi, math.pi)
            obs[19 + 4 * j : 23 + 4 * j] = d * math.cos(a), d * math.sin(a), v * math.cos(b), v * math.sin(b)
        return obs

    edge_obs = [
        observation(0, 0, 30.0, 1.0, 1.0),  # nothing perceived: min_clearance is +inf
        observation(5, 5, 40.0, 2.0, 1.0),  # crowded and close
        observation(1, 0, 0.05, 0.0, 1.7),  # at the goal, standing still, obstacle at contact
        observation(0, 1, 10.0, 0.0, 1.61),  # a robot at contact
        observation(5, 0, 60.0, 3.0, 14.9),  # far goal, everything at the sensor edge
        observation(5, 5, 0.0, 0.0, 1.6, 1.9),  # the most crowded scene: everything at contact, goal reached
        observation(5, 5, goal_max, speed_max, 1.6, 1.9, other_max, head_on=True),  # crowded, head-on, top speeds
        observation(5, 5, 65.0, 12.0, 1.6, 15.0, 12.0),  # crowded at strong-current speeds
    ]
    for goal in (0.0, 60.0, 61.0, 65.0, 70.7, 72.0, 100.0, goal_max):
        edge_obs.append(observation(2, 2, goal, 1.0, 2.0))
    for speed in (0.0, 2.0, 3.0, 3.05, 5.0, 12.0, speed_max):
        edge_obs.append(observation(2, 2, 30.0, speed, 2.0, other=speed))
    edge_net = [(0.0, 0.0, 0.0), (net_max, net_max, 2.0), (net_max, 0.0, 1.0), (0.0, net_max, 0.5)]
    situations = []
    for k, obs in enumerate(edge_obs):
        u, sp, w = edge_net[k % len(edge_net)]
        situations.append(enrich_situation(decode_situation(obs), water_speed=w, uncertainty=u, quantile_spread=sp))
    for _ in range(n):
        obs = observation(
            int(rng.integers(0, 6)),
            int(rng.integers(0, 6)),
            float(rng.uniform(0.0, goal_max)),
            draw_speed(speed_max),
            1.6,
            other=draw_speed(other_max),
        )
        situations.append(
            enrich_situation(
                decode_situation(obs),
                water_speed=float(rng.uniform(0.0, 2.0)),
                uncertainty=float(rng.uniform(0.0, net_max)),
                quantile_spread=float(rng.uniform(0.0, net_max)),
            )
        )
    return situations


def crowded_situations(seed: int, n: int = 20) -> list[RichSituation]:
    """
    The most crowded scenes (5 obstacles and 5 robots perceived), for the per-call time limit: a program's cost
    grows with the objects it loops over, so it is timed where there are the most.

    :param n: How many.
    :param seed: Seed of the draws.
    """
    rng = np.random.default_rng([seed, 1])
    out = []
    for _ in range(n):
        obs = np.zeros(39)
        obs[0:2] = rng.uniform(-50, 50, size=2)
        obs[2:4] = rng.uniform(-3, 3, size=2)
        d = np.sort(rng.uniform(1.7, 15.0, size=10))
        for i in range(5):
            a = rng.uniform(-math.pi, math.pi)
            obs[4 + 3 * i : 7 + 3 * i] = d[i] * math.cos(a), d[i] * math.sin(a), 1.0
        for j in range(5):
            a = rng.uniform(-math.pi, math.pi)
            obs[19 + 4 * j : 23 + 4 * j] = d[5 + j] * math.cos(a), d[5 + j] * math.sin(a), *rng.uniform(-3, 3, size=2)
        out.append(enrich_situation(decode_situation(obs), water_speed=1.0, uncertainty=10.0, quantile_spread=5.0))
    return out


# ------------------------------------------------------------------------------------------------ the child


def _set_limits(memory_mb: float, cpu_seconds: float) -> None:
    import resource

    # Limits are relative to what this interpreter already uses after its imports (numpy maps a lot of address
    # space), so the budget is the program's own.
    with open("/proc/self/statm") as handle:
        virtual = int(handle.read().split()[0]) * resource.getpagesize()
    limit = virtual + int(memory_mb * 2**20)
    resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
    used = resource.getrusage(resource.RUSAGE_SELF)
    cpu = math.ceil(used.ru_utime + used.ru_stime + cpu_seconds)
    resource.setrlimit(resource.RLIMIT_CPU, (cpu, cpu + 1))
    resource.setrlimit(resource.RLIMIT_FSIZE, (0, 0))  # no file can be written
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))


class _OverBudget(Exception):
    """Raised by the line counter to stop a call once it has run over its budget."""


def count_lines(function: Callable[[Any], Any], situation: Any, budget: int | None = None) -> int:
    """
    Python line events one call executes, counted with :func:`sys.settrace` in every frame it enters (the program's
    own and the guards it calls): a cost that is the same on every machine and under any load, unlike a timer.

    :param function: The compiled program.
    :param situation: Its argument.
    :param budget: Stop the call after this many lines (the result is then ``budget + 1``); ``None``: run it out.
    """
    count = 0

    def local(frame: Any, event: str, arg: Any) -> Any:
        nonlocal count
        if event == "line":
            count += 1
            if budget is not None and count > budget:
                raise _OverBudget  # CPython also unsets the tracer here: the rest of the call is not counted
        return local

    sys.settrace(lambda frame, event, arg: local)
    try:
        function(situation)
    except _OverBudget:
        pass
    finally:
        sys.settrace(None)
    return count


def run_tests(
    source: str, n_situations: int, seed: int, timing_calls: int, max_call_lines: int, max_call_us: float
) -> dict[str, Any]:
    """
    The unit tests of layer 3 (run inside the child): compile, call on every test situation, measure the cost.

    :return: ``{"ok": bool, "rule": str | None, "message": str, "lines": int | None, "median_us": float | None}``.
    """

    def failure(rule: str, message: str, lines: int | None = None, median_us: float | None = None) -> dict[str, Any]:
        return {"ok": False, "rule": rule, "message": message[:500], "lines": lines, "median_us": median_us}

    try:
        function = compile_program(source)
    except ProgramRejected as error:
        return failure(error.rule, error.message)
    situations = random_situations(n_situations, seed)
    for index, situation in enumerate(situations):
        try:
            value = function(situation)
        except MemoryError:
            return failure("memory", f"MemoryError on test situation {index}")
        except RecursionError:
            return failure("recursion", f"RecursionError on situation {index}")
        except Exception as error:  # any failure of the program is a verdict, not a crash of the validator
            return failure("runtime-error", f"{type(error).__name__}: {error} on test situation {index}")
        if type(value) not in (int, float):  # bool, numpy scalars, strings, None: the contract is a float
            return failure("output-type", f"returned {type(value).__name__} on test situation {index}")
        if not math.isfinite(value):
            return failure("non-finite", f"returned {value} on situation {index}")
        if not 0.0 <= value <= 1.0:
            return failure("out-of-range", f"returned {value} on situation {index}")
    # The cost is measured on the most crowded scenes: a loop over the perceived objects costs most there. The verdict
    # is decided by the line count, which no load can flip (a search's verdicts must be reproducible; a median time
    # under a 100 µs limit did flip on a busy CI core); the timer only backs it up against work done inside C calls,
    # which executes no Python line, and so has a wide limit.
    crowded = crowded_situations(seed)
    try:
        lines = max(count_lines(function, situation, max_call_lines) for situation in crowded)
        if lines > max_call_lines:
            message = f"a call executes over {max_call_lines} Python lines on the most crowded scenes (its budget)"
            return failure("too-slow", message, lines)
        samples = []
        for call in range(timing_calls):
            situation = crowded[call % len(crowded)]
            start = time.perf_counter()
            function(situation)
            samples.append(time.perf_counter() - start)
    except Exception as error:
        return failure("runtime-error", f"{type(error).__name__}: {error} on a crowded situation")
    median_us = float(np.median(samples)) * 1e6 if samples else 0.0
    if median_us > max_call_us:
        message = f"median call {median_us:.1f} µs on the most crowded scenes exceeds {max_call_us:.1f} µs"
        return failure("too-slow", message, lines, median_us)
    return {"ok": True, "rule": None, "message": "passed", "lines": lines, "median_us": median_us}


def _child_main() -> None:
    request = json.loads(sys.stdin.read())
    _set_limits(request["memory_mb"], request["cpu_seconds"])
    try:
        verdict = run_tests(
            request["source"],
            request["n_situations"],
            request["seed"],
            request["timing_calls"],
            request["max_call_lines"],
            request["max_call_us"],
        )
    except MemoryError:
        verdict = {"ok": False, "rule": "memory", "message": "MemoryError", "lines": None, "median_us": None}
    sys.stdout.write("\n" + json.dumps(verdict) + "\n")
    sys.stdout.flush()


if __name__ == "__main__":
    _child_main()
