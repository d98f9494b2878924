"""Integration: Eq. 5 fitness by deploying an IQN checkpoint, and ``guider evolve`` end to end (slow)."""

import argparse
import json

import pytest

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.commands.evolve import add_evolve_parser
from sb3_guider.evaluation.fitness import DeploymentFitness, fitness_protocol
from sb3_guider.evaluation.seeds import EVOLUTION_SEEDS
from sb3_guider.evolution import load_seed_library


def test_fitness_protocol_is_the_held_out_scenario():
    protocol = fitness_protocol("maritime", trials=3)
    condition = protocol.conditions[0]
    assert (condition.robots, condition.obstacles, condition.vortices, condition.max_steps) == (12, 4, 6, 360)
    assert condition.min_start_goal == 40.0
    assert condition.seeds.start in EVOLUTION_SEEDS and condition.seeds.stop <= EVOLUTION_SEEDS.stop
    assert fitness_protocol("terrestrial").conditions[0].vortices == 0
    with pytest.raises(ValueError, match="EVOLUTION_SEEDS"):
        fitness_protocol(first_seed=5)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    path = tmp_path_factory.mktemp("iqn") / "iqn.zip"
    env = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=2, seed=0)
    IQN("MultiRobotPolicy", env, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=100, seed=0).learn(300).save(path)
    return str(path)


@pytest.mark.slow
def test_deployment_fitness(checkpoint):
    sources = [dict(load_seed_library())["ada_distance"], dict(load_seed_library())["head_on"]]
    fitness = DeploymentFitness(checkpoint, "maritime", trials=1, workers=2, max_steps=40)
    results = fitness(sources)
    assert len(results) == 2
    for result in results:
        assert set(result.metrics) >= {"tsr", "cr", "act"}
        expected = result.metrics["tsr"] - 2 * result.metrics["cr"] - 0.5 * result.metrics["act"] / 60
        assert result.fitness == pytest.approx(expected)
    assert [r.fitness for r in fitness(sources)] == [r.fitness for r in results]  # same seeds: deterministic


@pytest.mark.slow
def test_evolve_cli(checkpoint, tmp_path):
    parser = argparse.ArgumentParser()
    add_evolve_parser(parser.add_subparsers())
    out = tmp_path / "evolve"
    args = parser.parse_args(
        ["evolve", "--env", "maritime", "--checkpoint", checkpoint, "--out", str(out), "--population", "3",
         "--generations", "2", "--trials", "1", "--max-steps", "30", "--workers", "2"]
    )  # fmt: skip
    assert args.func(args) == 0
    report = json.loads((out / "report.json").read_text())
    assert len(report["fitness_per_generation"]) == 2
    assert (out / "best_risk_alpha.py").exists() and (out / "fitness.png").exists()
