"""The program operator: crossover and mutation always give parseable code, deterministically for a seed."""

import ast

import numpy as np

from sb3_guider.evolution import Parent, ProgramOperator, check_static
from sb3_guider.evolution.restricted import ProgramRejected


def test_crossover_and_mutation_always_parse():
    operator = ProgramOperator()
    rng = np.random.default_rng(0)
    library = [source for _, source in operator.library]
    pool = list(library)
    produced = statically_valid = 0
    for step in range(400):
        first = pool[int(rng.integers(len(pool)))]
        second = pool[int(rng.integers(len(pool)))]
        if step % 2:
            result = operator.crossover(Parent(first), Parent(second), rng)
        else:
            result = operator.mutate(Parent(first), rng, "increase caution near fast head-on obstacles")
        if result.source is None:
            assert result.error
            continue
        produced += 1
        ast.parse(result.source)  # always parseable
        assert result.source != first
        try:
            check_static(result.source)
            statically_valid += 1
        except ProgramRejected:
            pass
        pool.append(result.source)  # offspring of offspring too
        pool = pool[-30:]
    assert produced > 350
    assert statically_valid / produced > 0.9


def test_operator_is_deterministic_for_a_seed():
    operator = ProgramOperator()
    a, b = (source for _, source in operator.library[:2])

    def run(seed):
        rng = np.random.default_rng(seed)
        return [operator.crossover(Parent(a), Parent(b), rng).source for _ in range(5)] + [
            operator.mutate(Parent(a), rng).source for _ in range(5)
        ]

    assert run(3) == run(3)
    assert run(3) != run(4)


def test_seed_fills_population_beyond_library():
    operator = ProgramOperator()
    results = operator.seed(8, np.random.default_rng(0))
    assert len(results) == 8
    assert [r.source for r in results[: len(operator.library)]] == [s for _, s in operator.library]
    for result in results:
        assert result.source is not None
        ast.parse(result.source)


def test_directed_mutations_apply_their_instruction():
    from sb3_guider.evolution.operators import DEFAULT_INSTRUCTIONS

    operator = ProgramOperator(parametric=True)
    ada = dict(operator.library)["ada_distance"]
    markers = {
        "increase caution near fast head-on obstacles": "r.vx - s.vx",
        "be less cautious when the nearest hazard is far or moving away": "return",
        "decay caution as the goal gets closer": "s.goal_distance",
        "use time to collision instead of raw distance": "s.ttc_",
        "add a rule that forces alpha = 0 when a collision is imminent": "return 0.0",
        "predict positions a few steps ahead and use the smallest predicted gap": "math.hypot",
    }
    assert set(markers) == set(DEFAULT_INSTRUCTIONS)
    rng = np.random.default_rng(0)
    for instruction, marker in markers.items():
        result = operator.mutate(Parent(ada), rng, instruction)
        assert result.detail["instruction_applied"], instruction
        assert marker in result.source and result.source != ada, (instruction, result.source)
        check_static(result.source)
    blind = operator.mutate(Parent(ada), rng, "something the operator does not know")
    assert blind.source is not None and not blind.detail["instruction_applied"]


def test_offspring_never_borrow_unbound_names_and_are_rarely_discarded():
    from sb3_guider.evolution import SandboxLimits, validate_many
    from sb3_guider.evolution.operators import DEFAULT_INSTRUCTIONS

    operator = ProgramOperator(parametric=True)
    rng = np.random.default_rng(1)
    pool = [source for _, source in operator.library]
    offspring = []
    for step in range(40):
        first, second = pool[int(rng.integers(len(pool)))], pool[int(rng.integers(len(pool)))]
        if step % 2:
            result = operator.crossover(Parent(first), Parent(second), rng)
        else:
            result = operator.mutate(Parent(first), rng, DEFAULT_INSTRUCTIONS[step % len(DEFAULT_INSTRUCTIONS)])
        if result.source is not None:
            offspring.append(result.source)
            pool.append(result.source)
    verdicts = validate_many(offspring, SandboxLimits(n_situations=40), workers=2)
    rules = [v.rule for v in verdicts if not v.ok]
    assert not {"unknown-name", "runtime-error"} & set(rules), rules  # no unbound or undefined names
    assert len(rules) / len(offspring) < 0.05, rules
