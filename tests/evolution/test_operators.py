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
