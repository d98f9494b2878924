"""The low-noise search of issue 25: scenario sets, tuned constants, behaviour dedup, tuned programs in the GA, the
paired bootstrap, and (slow) the in-process episode runner with common random numbers."""

import ast
import json
from pathlib import Path

import numpy as np
import pytest

from guider_envs import ScenarioConfig
from sb3_guider.evaluation.compare import ADA_PROGRAM
from sb3_guider.evaluation.seeds import EVALUATION_SEEDS, EVOLUTION_SEEDS
from sb3_guider.evolution import CachedValidator, EvolutionConfig, ProgramOperator, SandboxLimits, run_evolution
from sb3_guider.evolution.operators import PARAMETRIC_SEEDS
from sb3_guider.evolution.restricted import random_situations
from sb3_guider.evolution.risk import deploy_unchecked
from sb3_guider.experiments.risk_search import (
    HELDOUT_BLOCK,
    TEST_BLOCKS,
    ConstantTuner,
    EpisodeRunner,
    Episodes,
    MixFitness,
    ScenarioSet,
    behaviour_signature,
    constant_value,
    episodes_for_se,
    paired_bootstrap,
    plot_search,
    substitute,
    tunable_constants,
)

SEEDS = dict(PARAMETRIC_SEEDS)


@pytest.fixture(scope="module")
def validator():
    return CachedValidator(SandboxLimits(n_situations=40), workers=2)


class FakeRunner:
    """Scores a program by how close its α is to ``target`` on fixed situations (one 'episode' per situation)."""

    def __init__(self, target=0.6):
        self.target = target
        self.situations = random_situations(30, 5)
        self.played = []

    def run_program(self, source):
        self.played.append(source)
        adapter = deploy_unchecked(source)
        values = [adapter.safe_call(s) for s in self.situations]
        scores = np.array([-abs((1.0 if v is None else v) - self.target) for v in values])
        n = len(scores)
        return Episodes(scores, np.zeros(n), np.zeros(n), np.full(n, 30.0))

    def describe(self):
        return {"fake": self.target}


def test_scenario_sets_are_the_test_mix_on_disjoint_seeds():
    search, heldout = ScenarioSet("maritime", 3), ScenarioSet("maritime", 3, block=HELDOUT_BLOCK)
    conditions = search.conditions()
    assert [c.robots for c in conditions] == list(range(3, 13))
    assert {(c.obstacles, c.vortices, c.min_start_goal, c.max_steps) for c in conditions} == {(6, 6, 40.0, 360)}
    assert {c.vortices for c in ScenarioSet("terrestrial", 1).conditions()} == {0}
    seeds = lambda s: {seed for c in s.conditions() for seed in c.seeds}  # noqa: E731
    assert not seeds(search) & seeds(heldout)
    assert all(seed in EVOLUTION_SEEDS for seed in seeds(search) | seeds(heldout))
    assert all(seed in EVALUATION_SEEDS for seed in seeds(ScenarioSet("maritime", 2, block=TEST_BLOCKS["maritime"])))
    with pytest.raises(ValueError, match="EVOLUTION_SEEDS"):
        ScenarioSet("maritime", 2, block=5)


def test_tunable_constants_and_substitution():
    constants = tunable_constants(SEEDS["sigmoid_clearance"])
    assert [c.key for c in constants] == ["LOW", "HIGH", "MID", "WIDTH"]
    assert (constants[0].low, constants[0].high) == (0.001, 1.0)  # a CVaR level
    assert constants[2].log and constants[2].low == pytest.approx(0.8)
    inline = tunable_constants("def risk_alpha(s):\n    t = 0\n    for i in range(3):\n        t += 0.5\n"
                               "    return max(0.0, min(1.0, s.min_clearance / 10.0 * t))\n")  # fmt: skip
    assert [c.value for c in inline] == [0.5, 10.0]  # not the range bound, not the clamps, not 0
    changed = substitute(SEEDS["sigmoid_clearance"], {"MID": 7.5})
    assert "MID = 7.5" in changed and tunable_constants(changed)[2].value == 7.5


def test_tuner_improves_the_constants_of_a_fixed_structure(validator):
    runner = FakeRunner(target=0.6)
    tuner = ConstantTuner(runner, trials=12, seed=0, validator=validator)
    tuned, episodes, record = tuner.tune(SEEDS["constant"])
    assert record["trials"][0] == pytest.approx(-0.35)  # ALPHA = 0.25 as written is the first trial
    assert episodes.summary()["fitness"] > -0.1
    assert ast.dump(ast.parse(tuned)).count("Constant") == ast.dump(ast.parse(SEEDS["constant"])).count("Constant")
    again = ConstantTuner(FakeRunner(0.6), trials=12, seed=0, validator=validator).tune(SEEDS["constant"])[0]
    assert again == tuned  # seeded: the same program gets the same trials


def test_behaviour_identical_programs_are_scored_once():
    renamed = ADA_PROGRAM.replace("d =", "gap =").replace("d >=", "gap >=").replace("d /", "gap /")
    assert renamed != ADA_PROGRAM and behaviour_signature(renamed) == behaviour_signature(ADA_PROGRAM)
    runner = FakeRunner()
    fitness = MixFitness(runner)
    first, second, third = fitness([ADA_PROGRAM, renamed, SEEDS["constant"]])
    assert len(runner.played) == 2 and fitness.played == 2
    assert second.fitness == first.fitness and second.metrics["duplicate"] == 1.0
    assert "se" in first.metrics and len(first.episodes) == len(runner.situations)
    assert third.fitness != first.fitness


def test_behaviours_survive_a_restart(tmp_path):
    renamed = ADA_PROGRAM.replace("d =", "gap =").replace("d >=", "gap >=").replace("d /", "gap /")
    cache = str(tmp_path / "behaviours.jsonl")
    before = MixFitness(FakeRunner(), cache=cache)([ADA_PROGRAM])[0]
    runner = FakeRunner()
    again, duplicate = MixFitness(runner, cache=cache)([ADA_PROGRAM, renamed])
    assert runner.played == [] and again == before  # the same answer as before the restart, not a duplicate's
    assert duplicate.metrics["duplicate"] == 1.0 and duplicate.fitness == before.fitness


def test_the_ga_puts_tuned_programs_in_place_checkpoints_each_candidate_and_resumes(tmp_path, validator):
    config = EvolutionConfig(population=4, generations=3, seed=2)

    def run(out):
        runner = FakeRunner(0.6)
        fitness = MixFitness(runner, ConstantTuner(runner, trials=3, seed=0, validator=validator))
        result = run_evolution(config, ProgramOperator(parametric=True), fitness, out=out, validator=validator,
                               description=fitness.describe(), score_batch=1)  # fmt: skip
        return result, runner

    result, runner = run(tmp_path / "a")
    tuned = [i for g in result.generations for i in g.population if "tuned_from" in i.detail]
    assert tuned, "no candidate was tuned"
    for member in tuned:
        assert member.source != SEEDS.get(member.detail.get("seed"), "")
    lines = [json.loads(x) for x in (tmp_path / "a" / "scores.jsonl").read_text().splitlines()]
    assert any("source" in line for line in lines) and all("episodes" in line for line in lines)
    signature = [[(i.source, i.fitness) for i in g.population] for g in result.generations]
    # same seed, same search; a rerun on the finished checkpoint plays nothing
    assert [[(i.source, i.fitness) for i in g.population] for g in run(tmp_path / "b")[0].generations] == signature
    resumed, runner = run(tmp_path / "a")
    assert runner.played == [] and [[(i.source, i.fitness) for i in g.population] for g in resumed.generations] == signature
    assert Path(plot_search(str(tmp_path / "a"))).stat().st_size > 1000  # the fitness curve


def test_constant_programs_are_recognised_by_behaviour():
    assert constant_value(SEEDS["constant"]) == 0.25
    assert constant_value(substitute(SEEDS["constant"], {"ALPHA": 0.4})) == 0.4
    assert constant_value(ADA_PROGRAM) is None and constant_value(SEEDS["art_uncertainty"]) is None


def test_paired_bootstrap_and_episode_count():
    rng = np.random.default_rng(0)
    base = rng.normal(0.0, 1.0, 400)
    better = base + 0.2 + rng.normal(0.0, 0.1, 400)  # paired: the common noise cancels
    ci = paired_bootstrap(better, base)
    assert ci["low"] > 0.15 and ci["high"] < 0.25 and ci["mean"] == pytest.approx(0.2, abs=0.02)
    assert paired_bootstrap(base, base)["mean"] == 0.0
    assert episodes_for_se(rng.normal(0, 0.7, 1000), 0.03) == pytest.approx(544, rel=0.1)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv

    path = tmp_path_factory.mktemp("iqn") / "iqn.zip"
    env = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=2, seed=0)
    IQN("MultiRobotPolicy", env, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=100, seed=0).learn(300).save(path)
    return str(path)


@pytest.mark.slow
def test_episode_runner_plays_every_candidate_on_the_same_episodes(checkpoint):
    runner = EpisodeRunner([checkpoint, checkpoint], ScenarioSet("maritime", 1, robots=(3, 4), max_steps=30))
    ada = runner.run_program(ADA_PROGRAM)
    assert len(ada.scores) == 4 and np.isfinite(ada.scores).all()
    np.testing.assert_array_equal(runner.run_program(ADA_PROGRAM).scores, ada.scores)  # deterministic
    rich = runner.run_program(SEEDS["art_uncertainty"])  # reads U(s): the policy hands over its quantiles
    assert len(rich.scores) == 4


class _OnlyLastAction:
    """A collision risk that flags every action but the last, so under its veto every decision is action 8."""

    def collision_probability(self, observation):
        probability = np.ones((len(observation), 9))
        probability[:, 8] = 0.0
        return probability


def test_episode_runner_plays_under_a_veto_when_given_one(checkpoint, tmp_path):
    from sb3_guider.guidance.pgm import PGMConfig, PolicyGuidanceModel
    from sb3_guider.guidance.veto import SafetyVeto

    scenarios = ScenarioSet("maritime", 1, robots=(3,), max_steps=30)
    pgm = str(PolicyGuidanceModel(PGMConfig(safety_head=True)).save(tmp_path / "pgm.pt"))
    runner = EpisodeRunner([checkpoint], scenarios, veto=pgm, veto_threshold=0.4)
    assert runner.describe()["veto"] == {"pgm": pgm, "threshold": 0.4}
    assert "veto" not in EpisodeRunner([checkpoint], scenarios).describe()  # old searches' settings still match
    chosen = []

    class RecordingVeto(SafetyVeto):
        def __call__(self, obs, q_values):
            values = super().__call__(obs, q_values)
            chosen.extend(values.argmax(dim=1).tolist())
            return values

    runner._veto = RecordingVeto(_OnlyLastAction(), 0.5)  # the veto the runner hands to every episode
    runner.run_program(ADA_PROGRAM)
    assert chosen and set(chosen) == {8} and runner._veto.decisions == len(chosen)
    with pytest.raises(ValueError, match="no safety head"):
        EpisodeRunner([checkpoint], scenarios, veto=str(PolicyGuidanceModel(PGMConfig()).save(tmp_path / "plain.pt")))


@pytest.mark.slow
def test_a_function_that_fails_at_deployment_never_stops_an_evaluation(checkpoint):
    from sb3_guider.common.risk_adapters import AdaRisk
    from sb3_guider.evolution.risk import FunctionRisk

    runner = EpisodeRunner([checkpoint], ScenarioSet("maritime", 1, robots=(3,), max_steps=30))
    with pytest.warns(RuntimeWarning, match="raised.*ada-distance"):
        failing = runner.run(lambda: FunctionRisk(lambda s: 1 / 0))
    np.testing.assert_array_equal(failing.scores, runner.run(lambda: AdaRisk()).scores)  # the named fallback played
