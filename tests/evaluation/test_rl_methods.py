"""IQN-family methods assembled by name from a checkpoint and a risk adapter, through the harness."""

import numpy as np
import pytest

from guider_envs import ScenarioConfig
from sb3_guider import IQN, MultiRobotReplayBuffer, MultiRobotVecEnv
from sb3_guider.common.risk_adapters import ARTRisk
from sb3_guider.evaluation import MethodSpec, evaluate
from sb3_guider.evaluation.methods import method_factory

from .helpers import tiny_protocol


def trained_checkpoint(tmp_path) -> str:
    venv = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2), n_worlds=2, seed=0)
    model = IQN("MultiRobotPolicy", venv, replay_buffer_class=MultiRobotReplayBuffer, learning_starts=100, seed=0)
    model.learn(300)
    path = str(tmp_path / "iqn.zip")
    model.save(path)
    return path


def test_iqn_family_is_evaluated_on_identical_scenarios(tmp_path):
    checkpoint = trained_checkpoint(tmp_path)
    specs = [MethodSpec(name, {"checkpoint": checkpoint}) for name in ("iqn", "ada-iqn", "art-iqn")]
    results = evaluate(specs, tiny_protocol(), workers=1, progress=False)
    seeds = {
        spec.display: sorted((e.condition, e.scenario_seed) for e in results.episodes if e.label == spec.display)
        for spec in specs
    }
    assert seeds["iqn"] == seeds["ada-iqn"] == seeds["art-iqn"] and len(seeds["iqn"]) == 6
    for label in ("iqn", "ada-iqn", "art-iqn"):
        summary = results.summary(label)
        assert 0.0 <= summary["cr"].mean <= 1.0 and summary["time_ms"].mean > 0


def test_art_iqn_method_resets_its_forecaster_per_episode(tmp_path):
    method = method_factory("art-iqn")(checkpoint=trained_checkpoint(tmp_path))
    assert isinstance(method.risk_adapter, ARTRisk)
    obs = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=1).reset()
    method.reset(np.ones(3, dtype=bool))
    for _ in range(3):
        actions, _ = method.predict(obs)
        assert actions.shape == (3,)
    assert method.risk_adapter._steps.tolist() == [3, 3, 3]
    method.reset(np.ones(3, dtype=bool))
    assert method.risk_adapter._steps.tolist() == [0, 0, 0]


def test_every_method_of_table_3_and_the_ablations_is_registered():
    from sb3_guider.evaluation.methods import registered_methods

    expected = {"iapf", "rvo", "iqn", "ada-iqn", "art-iqn", "ieqn", "guider", "guider-wo-ra", "guider-ada", "guider-art"}
    assert expected <= set(registered_methods())


def test_guider_method_deploys_a_validated_program(tmp_path):
    checkpoint = trained_checkpoint(tmp_path)
    program = tmp_path / "risk_alpha.py"
    program.write_text("def risk_alpha(s):\n    return 0.2 if s.min_clearance < 3.0 else 1.0\n")
    method = method_factory("guider")(checkpoint=checkpoint, program=str(program))
    obs = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=1).reset()
    actions, _ = method.predict(obs)
    assert actions.shape == (3,)
    hostile = tmp_path / "hostile.py"
    hostile.write_text("def risk_alpha(s):\n    return open('/etc/passwd') and 1.0\n")
    with pytest.raises(ValueError, match="open"):
        method_factory("guider")(checkpoint=checkpoint, program=str(hostile))


def test_the_knowledge_source_and_its_distillation_are_evaluated_as_policies(tmp_path):
    import torch as th

    from sb3_guider.guidance import PGMConfig, PolicyGuidanceModel

    th.manual_seed(0)
    model = PolicyGuidanceModel(PGMConfig(d_model=32, n_heads=2, d_ff=64)).eval()
    path = str(model.save(tmp_path / "pgm.pt"))
    policy = method_factory("pgm")(path=path)
    obs = MultiRobotVecEnv(scenario=ScenarioConfig(n_robots=3), n_worlds=1, seed=1).reset()
    actions, _ = policy.predict(obs)
    assert actions.tolist() == model.probabilities(obs)[0].argmax(dim=1).tolist()  # the fine head's argmax

    specs = [MethodSpec("pgm", {"path": path}), MethodSpec("planner", {"world": "terrestrial"}, label="teacher")]
    protocol = tiny_protocol(
        world="terrestrial", defaults={"obstacles": 2, "vortices": 0, "min_start_goal": 30.0, "max_steps": 40, "trials": 3}
    )
    results = evaluate(specs, protocol, workers=1, progress=False)
    assert {e.label for e in results.episodes} == {"pgm", "teacher"} and len(results.episodes) == 12
    with pytest.raises(ValueError, match="unknown world 'lake'"):
        method_factory("planner")(world="lake")
