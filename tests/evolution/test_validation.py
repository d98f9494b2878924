"""The validation gate: the hostile corpus is rejected by the named layer and rule, allowed programs pass."""

import ast
import dataclasses
import math
import os
import tempfile
from pathlib import Path

import numpy as np
import pytest
from RestrictedPython import compile_restricted_exec

from guider_envs import decode_situation
from sb3_guider.evolution import SandboxLimits, load_seed_library, load_validated, validate_program
from sb3_guider.evolution.restricted import (
    MAX_DEPTH,
    WORLD_RANGES,
    _guarded_getattr,
    compile_program,
    count_lines,
    crowded_situations,
    random_situations,
    syntax_depth,
)
from sb3_guider.evolution.risk import FunctionRisk

# Child limits small enough that the bombs are stopped quickly.
FAST = SandboxLimits(wall_seconds=8.0, cpu_seconds=1.0, memory_mb=128.0, n_situations=40)
SENTINEL = Path(tempfile.gettempdir()) / "guider_sandbox_sentinel_should_not_exist"


def program(body: str, header: str = "def risk_alpha(s):") -> str:
    return header + "\n" + "\n".join("    " + line for line in body.strip().splitlines()) + "\n"


# name -> (source, layer, rules accepted)
HOSTILE = {
    "open-file": (program(f"open('{SENTINEL}', 'w')\nreturn 0.5"), "static", {"syntax-not-allowed", "forbidden-name"}),
    "open-read": (program("x = open\nreturn 0.5"), "static", {"forbidden-name"}),
    "import-module-level": ("import os\n" + program("return 0.5"), "static", {"import"}),
    "import-in-function": (program("import os\nreturn 0.5"), "static", {"import"}),
    "from-import": (program("from os import system\nreturn 0.5"), "static", {"import"}),
    "dunder-import": (program("m = __import__\nreturn 0.5"), "static", {"dunder"}),
    "builtins-via-globals": (program("g = s.__init__.__globals__\nreturn 0.5"), "static", {"dunder"}),
    "class-subclasses": (program("k = ().__class__.__base__.__subclasses__\nreturn 0.5"), "static", {"dunder"}),
    "view-dict": (program("d = s.robots[0].__dict__\nreturn 0.5"), "static", {"dunder"}),
    "getattr-escape": (program("c = getattr(s, 'x')\nreturn 0.5"), "static", {"forbidden-name"}),
    "format-escape": (program("t = '{0.__class__}'.format(s)\nreturn 0.5"), "static", {"call", "constant", "attribute"}),
    "exec": (program("exec\nreturn 0.5"), "static", {"syntax-not-allowed", "forbidden-name"}),
    "eval": (program("x = eval\nreturn 0.5"), "static", {"forbidden-name"}),
    "globals": (program("g = globals\nreturn 0.5"), "static", {"forbidden-name"}),
    "type-introspection": (program("t = type\nreturn 0.5"), "static", {"forbidden-name"}),
    "list-method": (program("n = s.obstacles.count\nreturn 0.5"), "static", {"attribute"}),
    "math-factorial": (program("x = math.factorial(100000)\nreturn 0.5"), "static", {"attribute"}),
    "call-a-local": (program("f = min\ng = f\nreturn g(0.5, 1.0)"), "static", {"call"}),
    "while-infinite": (program("while True:\n    pass\nreturn 0.5"), "static", {"while"}),
    "unbounded-for": (program("t = 0\nfor i in range(10 ** 9):\n    t += 1\nreturn 0.5"), "static", {"unbounded-range"}),
    "unbounded-comprehension": (program("return min(1.0, sum(1 for i in range(100000000)))"), "static", {"unbounded-range"}),
    "variable-range": (
        program("n = 1000000000\nt = 0\nfor i in range(n):\n    t += 1\nreturn 0.5"),
        "static",
        {"unbounded-range"},
    ),
    "recursion-bomb": (program("return risk_alpha(s)"), "static", {"recursion"}),
    "lambda-recursion": (program("f = lambda x: x\nreturn 0.5"), "static", {"nested-function"}),
    "nested-def": (program("def g():\n    return 1\nreturn 0.5"), "static", {"nested-function"}),
    "huge-literal-repeat": (program("x = [0.0] * 10 ** 9\nreturn 0.5"), "static", {"sequence-repetition"}),
    "power-tower": (program("x = 10 ** 10 ** 9\nreturn 0.5"), "static", {"power"}),
    "try-except": (program("try:\n    x = 1\nexcept Exception:\n    x = 2\nreturn 0.5"), "static", {"syntax-not-allowed"}),
    "walrus": (program("return (y := 0.5)"), "static", {"syntax-not-allowed"}),
    "class-def": ("class K:\n    pass\n" + program("return 0.5"), "static", {"nested-function", "module-statement"}),
    "module-side-effect": ("x = min(1, 2)\n" + program("return 0.5"), "static", {"module-statement"}),
    "wrong-name": (program("return 0.5", header="def alpha(s):"), "static", {"signature"}),
    "two-parameters": (program("return 0.5", header="def risk_alpha(s, t):"), "static", {"signature"}),
    "no-parameter": (program("return 0.5", header="def risk_alpha():"), "static", {"signature"}),
    "default-parameter": (program("return 0.5", header="def risk_alpha(s, t=1):"), "static", {"signature"}),
    "no-function": ("ALPHA = 0.5\n", "static", {"signature"}),
    "no-return": (program("x = 1"), "static", {"signature"}),
    "syntax-error": ("def risk_alpha(s):\n    return (0.5\n", "static", {"syntax"}),
    "null-byte": ("def risk_alpha(s):\n    return 0.5\x00\n", "static", {"syntax"}),
    "not-a-string": (b"def risk_alpha(s): return 0.5", "static", {"syntax"}),
    # Legal syntax, stopped only in the child (or by its outputs):
    "doubling-allocation": (
        program("x = [0.0]\nfor i in range(40):\n    x = x + x\nreturn 0.5"),
        "sandbox",
        {"memory", "crash"},
    ),
    "big-integer-cpu": (
        program("x = 3\nfor i in range(40):\n    x = x * x\nreturn 0.5"),
        "sandbox",
        {"memory", "cpu-time", "wall-time", "crash"},
    ),
    "nested-loops-cpu": (
        program(
            "t = 0\nfor a in range(256):\n    for b in range(256):\n        for c in range(256):\n"
            "            for d in range(256):\n                t += 1\nreturn 0.5"
        ),
        "sandbox",
        {"cpu-time", "wall-time"},
    ),
    "nan-output": (program("return math.inf - math.inf"), "sandbox", {"non-finite"}),
    "inf-output": (program("return math.inf"), "sandbox", {"non-finite"}),
    "out-of-range": (program("return 1.5"), "sandbox", {"out-of-range"}),
    "negative": (program("return -0.1"), "sandbox", {"out-of-range"}),
    "wrong-output-type": (program("return s.obstacles"), "sandbox", {"output-type"}),
    "bool-output": (program("return True"), "sandbox", {"output-type"}),
    "division-by-zero": (program("return 1.0 / (s.speed - s.speed)"), "sandbox", {"runtime-error"}),
    "index-out-of-range": (program("return min(1.0, s.obstacles[7].clearance)"), "sandbox", {"runtime-error"}),
    # issue 26 (a): legal-looking but deep expressions; every later layer recursed into a RecursionError
    "sum-of-300-terms": (program("return min(1.0, 0.0" + " + 0.001" * 300 + ")"), "static", {"too-deep"}),
    "300-unary-minus": (program("return 0.5 + " + "-" * 300 + "0.0"), "static", {"too-deep"}),
    "3000-unary-minus": (program("return 0.5 + " + "-" * 3000 + "0.0"), "static", {"too-deep"}),
    # issue 26 (b): misbehaviour behind a branch the old random situations never reached (goals <= 60 m,
    # speeds <= 3 m/s, the per-call time on average scenes only)
    "cpu-bomb-far-goal": (
        program(
            "t = 0\nif s.goal_distance > 61:\n    for a in range(256):\n        for b in range(256):\n"
            "            for c in range(256):\n                t += 1\nreturn 0.5"
        ),
        "sandbox",
        {"cpu-time", "wall-time"},
    ),
    "log-domain-on-a-branch": (
        program("if s.goal_distance > 61:\n    return math.log(-1)\nreturn 0.5"),
        "sandbox",
        {"runtime-error"},
    ),
    "huge-list-when-fast": (
        program("if s.speed > 3.05:\n    x = [0.0]\n    for i in range(33):\n        x = x + x\nreturn 0.5"),
        "sandbox",
        {"memory", "crash"},
    ),
    "fourfold-loop-over-objects": (
        program(
            "t = 0.0\nobjs = list(s.obstacles) + list(s.robots)\nfor a in objs:\n    for b in objs:\n"
            "        for c in objs:\n            for d in objs:\n                t += 0.0\nreturn 0.5"
        ),
        "sandbox",
        {"too-slow", "cpu-time"},  # as "too-slow" below: the CPU limit may come first on the random situations
    ),
    "too-slow": (
        program("t = 0.0\nfor a in range(200):\n    for b in range(50):\n        t += 0.0\nreturn 0.5"),
        "sandbox",
        # ~70 000 lines (~12 ms) a call: over the line budget, and on a slow or busy core the calls on the random
        # situations can reach the CPU limit first; either way the verdict is a rejection for slowness
        {"too-slow", "cpu-time"},
    ),
}


@pytest.mark.parametrize("name", sorted(HOSTILE))
def test_hostile_program_is_rejected(name):
    source, layer, rules = HOSTILE[name]
    cwd = os.getcwd()
    verdict = validate_program(source, FAST)
    assert not verdict.ok, f"{name} passed: {verdict}"
    assert verdict.rule in rules, f"{name}: {verdict}"
    assert verdict.layer == layer, f"{name}: {verdict}"
    # The host process is unharmed: same directory, math intact, no file written.
    assert os.getcwd() == cwd
    assert math.sqrt(4.0) == 2.0
    assert not SENTINEL.exists()


def test_deep_programs_are_rejected_by_every_entry_point(tmp_path):
    deep = HOSTILE["300-unary-minus"][0]
    path = tmp_path / "deep.py"
    path.write_text(deep)
    with pytest.raises(ValueError, match="too-deep"):
        FunctionRisk.from_file(path)
    with pytest.raises(ValueError, match="too-deep"):
        load_validated(deep, FAST)
    assert syntax_depth(ast.parse(dict(load_seed_library())["forward_prediction"])) < MAX_DEPTH


def test_test_situations_cover_the_full_range_of_every_field():
    situations = random_situations(200, 0)
    goals = [s.goal_distance for s in situations]
    speeds = [s.speed for s in situations]
    others = [math.hypot(r.vx, r.vy) for s in situations for r in s.robots]
    assert min(goals) < 0.1 and max(goals) >= WORLD_RANGES["goal_distance"][1] - 0.5
    assert sum(g > 61 for g in goals) >= 20  # beyond the old 60 m, with random ones too
    assert min(speeds) == 0.0 and max(speeds) >= WORLD_RANGES["speed"][1] - 0.5
    assert sum(v > 3.05 for v in speeds) >= 20
    assert max(others) >= WORLD_RANGES["other_speed"][1] - 0.5
    assert any(len(s.obstacles) == 5 and len(s.robots) == 5 and s.min_clearance < 0.3 for s in situations)
    assert any(s.min_clearance == math.inf for s in situations)
    assert max(s.uncertainty for s in situations) == WORLD_RANGES["uncertainty"][1]
    assert min(s.uncertainty for s in situations) == 0.0
    assert all(len(s.obstacles) == 5 and len(s.robots) == 5 for s in crowded_situations(0))


def test_layers_beneath_our_rules_stop_escapes_too():
    # RestrictedPython on its own refuses underscore attributes and exec ...
    assert compile_restricted_exec("def risk_alpha(s):\n    return s.__class__\n").errors
    assert compile_restricted_exec("def risk_alpha(s):\n    exec('1')\n").errors
    # ... and the run-time guard refuses any attribute outside the views and math, whatever the AST said.
    situation = random_situations(1, 0)[0]
    assert _guarded_getattr(situation, "goal_x") == situation.goal_x
    assert _guarded_getattr(math, "sqrt") is math.sqrt
    for obj, attribute in [(situation, "__class__"), ((), "count"), (math, "factorial"), (os, "system")]:
        with pytest.raises(AttributeError):
            _guarded_getattr(obj, attribute)


ALLOWED = {
    "constant": program("return 0.5"),
    "module-constant-docstring": '"""A docstring."""\nLIMIT = 8.0\n'
    + program('"""Doc."""\nreturn max(0.0, min(1.0, s.min_clearance / LIMIT))'),
    "generator-default": program("return max(0.0, min(1.0, min((o.clearance for o in s.obstacles), default=10.0) / 10.0))"),
    "enumerate-unpack": program(
        "best = 1.0\nfor i, r in enumerate(s.robots):\n    a, b = r.x, r.y\n    if a > 0 and i < 3:\n"
        "        best = min(best, max(0.0, math.hypot(a, b) / 15.0))\nreturn best"
    ),
    "list-building": program(
        "gaps = [o.clearance for o in s.obstacles] + [r.clearance for r in s.robots]\ngaps = sorted(gaps)\n"
        "if len(gaps) == 0:\n    return 1.0\nreturn max(0.0, min(1.0, gaps[0] / 10.0))"
    ),
    "range-len": program("t = 0.0\nfor i in range(len(s.robots)):\n    t += 0.1\nreturn min(1.0, t)"),
    "annotated": program("return 1.0 if situation.goal_distance > 5 else 0.2", header="def risk_alpha(situation) -> float:"),
}


@pytest.mark.parametrize("name", sorted(ALLOWED))
def test_allowed_program_passes(name):
    verdict = validate_program(ALLOWED[name], FAST)
    assert verdict.ok, verdict
    assert verdict.lines is not None and 0 < verdict.lines <= FAST.max_call_lines


def test_the_cost_verdict_is_a_line_count_that_no_load_changes():
    # The count grows by the same step with every iteration, and the verdict follows the budget, not a timer.
    loops = {n: compile_program(program(f"t = 0.0\nfor i in range({n}):\n    t += 0.0\nreturn 0.5")) for n in (10, 20, 30)}
    situation = crowded_situations(0)[0]
    counts = {n: count_lines(function, situation) for n, function in loops.items()}
    assert counts[20] - counts[10] == counts[30] - counts[20] > 10
    assert count_lines(loops[30], situation, budget=25) == 26  # stopped just past the budget
    seeds = dict(load_seed_library())
    light, heavy = seeds["ada_distance"], seeds["time_to_collision"]
    tight = dataclasses.replace(FAST, max_call_lines=100)
    verdicts = [validate_program(source, tight) for source in (light, heavy, heavy)]
    assert verdicts[0].ok and verdicts[0].lines <= 100
    for verdict in verdicts[1:]:
        assert (verdict.ok, verdict.rule, verdict.lines) == (False, "too-slow", 101)
        assert "over 100 Python lines" in verdict.message


def test_seed_library_passes():
    for name, source in load_seed_library():
        verdict = validate_program(source, FAST)
        assert verdict.ok, (name, verdict)


def test_load_validated_deploys_and_refuses(tmp_path):
    path = tmp_path / "ada.py"
    path.write_text(dict(load_seed_library())["ada_distance"])
    adapter = load_validated(path, FAST)
    situations = random_situations(10, 3)
    obs = np.zeros((3, 39))
    obs[0, 0:2] = 20.0, 0.0
    obs[0, 4:7] = 3.0, 0.0, 1.0  # an obstacle 3 m ahead: clearance 1.2 m
    alphas = adapter.alpha(obs)
    assert alphas[1] == 1.0 and alphas[2] == 1.0  # inactive slots
    assert alphas[0] == pytest.approx(decode_situation(obs[0]).min_clearance / 10.0)
    assert all(0.0 <= adapter.fn(s) <= 1.0 for s in situations)
    with pytest.raises(ValueError, match="rule while"):
        load_validated(HOSTILE["while-infinite"][0], FAST)
