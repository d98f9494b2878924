"""The GA loop with a toy fitness: improves, is deterministic for a seed, resumes after a kill, writes its report."""

import itertools
import json

import pytest

from sb3_guider.evaluation.metrics import paper_fitness
from sb3_guider.evolution import (
    CachedValidator,
    EvolutionConfig,
    ProgramOperator,
    SandboxLimits,
    load_validated,
    run_evolution,
)
from sb3_guider.evolution.report import write_report
from sb3_guider.evolution.toy_fitness import ToyFitness

CONFIG = EvolutionConfig(population=6, generations=4, seed=1)


@pytest.fixture(scope="module")
def validator():
    # One cache for the module: the verdict depends only on the text, and every child costs ~0.4 s.
    return CachedValidator(SandboxLimits(n_situations=60), workers=2)


def signature(result):
    return [[(i.id, i.source, i.fitness, i.parents) for i in g.population] for g in result.generations]


def test_config_defaults_are_the_papers():
    config = EvolutionConfig()
    assert (config.population, config.generations, config.elites) == (10, 10, 1)
    assert (config.crossover_p, config.mutation_p, config.tournament) == (0.7, 0.2, 2)
    with pytest.raises(ValueError, match="elites"):
        EvolutionConfig(elites=10)
    assert paper_fitness(1.0, 0.0, 60.0) == pytest.approx(0.5)


def test_toy_fitness_improves_deterministically(validator, tmp_path):
    first = run_evolution(CONFIG, ProgramOperator(), ToyFitness(), out=tmp_path / "a", validator=validator)
    second = run_evolution(CONFIG, ProgramOperator(), ToyFitness(), out=tmp_path / "b", validator=validator)
    assert signature(first) == signature(second)
    best = [row["best"] for row in first.fitness_per_generation()]
    assert all(later >= earlier for earlier, later in itertools.pairwise(best))  # elitism
    assert best[-1] > best[0]
    assert first.best.fitness == best[-1]
    lineage = first.lineage()
    assert lineage[0]["id"] == first.best.id
    assert any(entry["origin"] == "seed" for entry in lineage)

    report = write_report(first, tmp_path / "a")
    assert (tmp_path / "a" / "fitness.png").stat().st_size > 0
    assert 0.0 <= report["discarded_share"] < 1.0
    assert json.loads((tmp_path / "a" / "report.json").read_text())["best"]["id"] == first.best.id
    adapter = load_validated(tmp_path / "a" / "best_risk_alpha.py")  # the saved best deploys through the gate
    assert adapter.fn(ToyFitness().situations[0]) >= 0.0


class Killed(Exception):
    pass


class KillAt(ToyFitness):
    """Dies when asked to score generation ``at`` (after generations before it were checkpointed)."""

    def __init__(self, at):
        super().__init__()
        self.at = at

    def __call__(self, sources):
        if len(self.calls) == self.at:
            raise Killed
        return super().__call__(sources)


def test_resume_after_kill_between_generations(validator, tmp_path):
    reference = run_evolution(CONFIG, ProgramOperator(), ToyFitness(), out=tmp_path / "ref", validator=validator)
    with pytest.raises(Killed):
        run_evolution(CONFIG, ProgramOperator(), KillAt(2), out=tmp_path / "run", validator=validator)
    lines = (tmp_path / "run" / "generations.jsonl").read_text().splitlines()
    assert len(lines) == 2
    again = ToyFitness()
    resumed = run_evolution(CONFIG, ProgramOperator(), again, out=tmp_path / "run", validator=validator)
    assert signature(resumed) == signature(reference)
    # A second rerun finds every generation done and scores nothing.
    idle = ToyFitness()
    run_evolution(CONFIG, ProgramOperator(), idle, out=tmp_path / "run", validator=validator)
    assert idle.calls == []
    # Programs scored before the kill are not scored again.
    scored = [json.loads(line)["hash"] for line in (tmp_path / "run" / "scores.jsonl").read_text().splitlines()]
    assert len(scored) == len(set(scored))
    # More generations extend a run; other settings are refused.
    longer = run_evolution(
        EvolutionConfig(population=6, generations=5, seed=1),
        ProgramOperator(),
        ToyFitness(),
        out=tmp_path / "run",
        validator=validator,
    )
    assert len(longer.generations) == 5
    with pytest.raises(ValueError, match="other settings"):
        run_evolution(
            EvolutionConfig(population=6, generations=4, seed=2),
            ProgramOperator(),
            ToyFitness(),
            out=tmp_path / "run",
            validator=validator,
        )


def test_a_deep_program_is_discarded_and_the_search_goes_on(validator, tmp_path):
    # issue 26 (a): a sum of 300 terms used to raise RecursionError out of the validator and stop the search
    seeds = tmp_path / "seeds"
    seeds.mkdir()
    (seeds / "a_deep.py").write_text("def risk_alpha(s):\n    return min(1.0, 0.0" + " + 0.001" * 300 + ")\n")
    (seeds / "b_ada.py").write_text("def risk_alpha(s):\n    return max(0.001, min(1.0, s.min_clearance / 10.0))\n")
    config = EvolutionConfig(population=3, generations=2, seed=0)
    result = run_evolution(config, ProgramOperator(seeds), ToyFitness(), validator=validator)
    rejected = [i for g in result.generations for i in g.discarded]
    assert any(i.validation is not None and i.validation.rule == "too-deep" for i in rejected)
    assert len(result.generations) == 2 and result.best.fitness is not None
