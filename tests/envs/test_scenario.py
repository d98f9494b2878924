import math

import numpy as np
import pytest

from guider_envs import (
    MARITIME_PHYSICS,
    TERRESTRIAL_PHYSICS,
    BatchedWorld,
    Curriculum,
    CurriculumStage,
    PhysicsConfig,
    RewardConfig,
    ScenarioConfig,
    ScenarioError,
    SpawnRules,
    dense_curriculum,
    generate_scenario,
    named_curriculum,
    paper_curriculum,
)


def pairwise(points):
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    return d[np.triu_indices(len(points), 1)]


def check_spawn_rules(s, config, physics):
    rules, rc = config.spawn, physics.vortex_core_radius
    assert (s.n_robots, s.n_obstacles, s.n_vortices) == (config.n_robots, config.n_obstacles, config.n_vortices)
    assert np.all(np.linalg.norm(s.goals - s.starts, axis=1) >= config.min_start_goal)
    assert np.all((s.starts >= rules.robot_margin) & (s.starts <= config.map_size - rules.robot_margin))
    assert np.all((s.goals >= rules.robot_margin) & (s.goals <= config.map_size - rules.robot_margin))
    assert np.all(pairwise(s.starts) > rules.robot_spacing)
    assert np.all(pairwise(s.goals) > rules.robot_spacing)
    anchors = np.concatenate([s.starts, s.goals])
    if s.n_vortices:
        assert np.all((s.vortex_centers >= rc) & (s.vortex_centers <= config.map_size - rc))
        assert np.linalg.norm(s.vortex_centers[:, None] - anchors[None], axis=-1).min() >= rc + rules.clearance
        for i in range(s.n_vortices):
            for j in range(i):
                d = np.linalg.norm(s.vortex_centers[i] - s.vortex_centers[j])
                vi, vj = s.vortex_edge_speeds[i], s.vortex_edge_speeds[j]
                if s.vortex_clockwise[i] == s.vortex_clockwise[j]:
                    assert d >= rc * (vi + vj) / rules.vortex_relative_speed
                else:
                    assert d >= 2 * rc + rc * max(vi, vj) / (rules.vortex_opposite_ratio * min(vi, vj)) - 1e-9
        lo, hi = physics.vortex_edge_speed
        assert np.all((s.vortex_edge_speeds >= lo) & (s.vortex_edge_speeds <= hi))
    if s.n_obstacles:
        assert np.linalg.norm(s.obstacles[:, None] - anchors[None], axis=-1).min() >= 1.0 + rules.clearance
        assert np.all((s.obstacles >= rules.obstacle_margin) & (s.obstacles <= config.map_size - rules.obstacle_margin))
        if s.n_obstacles > 1:
            assert np.all(pairwise(s.obstacles) > 2.0)
        if s.n_vortices:
            assert np.linalg.norm(s.obstacles[:, None] - s.vortex_centers[None], axis=-1).min() > rc + 1.0
    assert np.all((s.headings >= 0) & (s.headings < 2 * math.pi))
    assert np.all((s.speeds >= 0) & (s.speeds <= physics.max_speed))


def test_spawn_rules_hold_on_1000_random_scenarios():
    rng = np.random.default_rng(1234)
    configs = [
        ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2, min_start_goal=30),
        ScenarioConfig(n_robots=7, n_obstacles=6, n_vortices=6, min_start_goal=40),
        ScenarioConfig(n_robots=12, n_obstacles=10, n_vortices=8, min_start_goal=40),
        ScenarioConfig(n_robots=5, n_obstacles=4, n_vortices=0, min_start_goal=35),
    ]
    for k in range(1000):
        config = configs[k % len(configs)]
        check_spawn_rules(generate_scenario(config, MARITIME_PHYSICS, rng), config, MARITIME_PHYSICS)


def test_same_seed_same_scenario_and_seed_changes_it():
    config = ScenarioConfig(n_robots=7, n_obstacles=6, n_vortices=6, min_start_goal=40, seed=5)
    a, b = generate_scenario(config, MARITIME_PHYSICS), generate_scenario(config, MARITIME_PHYSICS)
    c = generate_scenario(config.replace(seed=6), MARITIME_PHYSICS)
    for field in ("starts", "goals", "headings", "speeds", "obstacles", "vortex_centers", "vortex_edge_speeds"):
        assert np.array_equal(getattr(a, field), getattr(b, field))
    assert not np.array_equal(a.starts, c.starts)


def test_explicit_seeds_reproduce_scenarios_regardless_of_batch():
    config = ScenarioConfig(n_robots=3, n_obstacles=2, n_vortices=2, min_start_goal=30)
    big = BatchedWorld(8, config)
    big.reset_worlds([5, 2], seeds=[101, 102])
    small = BatchedWorld(1, config)
    small.reset_worlds([0], seeds=[102])
    assert np.array_equal(big.positions[2], small.positions[0])
    assert np.array_equal(big.positions[2], generate_scenario(config, MARITIME_PHYSICS, 102).starts @ [1, 1j])


@pytest.mark.parametrize(
    ("config", "rule"),
    [
        (ScenarioConfig(n_robots=3, min_start_goal=70), "min_start_goal"),
        (ScenarioConfig(n_robots=60, n_obstacles=0, n_vortices=0, min_start_goal=30), "robots"),
        (ScenarioConfig(n_robots=3, n_obstacles=500, n_vortices=0), "obstacles"),
        (ScenarioConfig(n_robots=3, n_obstacles=0, n_vortices=80), "vortices"),
    ],
)
def test_impossible_requests_raise_scenario_error_naming_the_rule(config, rule):
    config = config.replace(spawn=SpawnRules(max_draws=4000), seed=0)
    with pytest.raises(ScenarioError, match=rule):
        generate_scenario(config, MARITIME_PHYSICS)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"n_robots": -1},
        {"n_robots": 0},
        {"n_obstacles": -2},
        {"n_vortices": 1.5},
        {"min_start_goal": float("nan")},
        {"map_size": 0.0},
        {"map_size": float("inf")},
        {"seed": -3},
    ],
)
def test_invalid_scenario_values_raise_value_error(kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        ScenarioConfig(**kwargs)


@pytest.mark.parametrize(
    ("cls", "kwargs"),
    [
        (PhysicsConfig, {"dt": 0.0}),
        (PhysicsConfig, {"drag": -0.1}),
        (PhysicsConfig, {"sensor_range": float("nan")}),
        (PhysicsConfig, {"angular_mode": "sideways"}),
        (RewardConfig, {"goal": float("inf")}),
        (SpawnRules, {"max_draws": 0}),
    ],
)
def test_invalid_physics_and_reward_values_raise(cls, kwargs):
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        cls(**kwargs)


def test_vortices_in_a_world_without_currents_are_rejected():
    with pytest.raises(ValueError, match="without currents"):
        BatchedWorld(1, ScenarioConfig(n_vortices=2), TERRESTRIAL_PHYSICS)


def test_paper_curriculum_follows_table_1():
    curriculum = paper_curriculum()
    assert [s.start_step for s in curriculum.stages] == [0, 500_000, 1_000_000]
    rows = [
        (s.scenario.n_robots, s.scenario.n_obstacles, s.scenario.n_vortices, s.scenario.min_start_goal)
        for s in curriculum.stages
    ]
    assert rows == [(3, 2, 2, 30.0), (5, 4, 4, 35.0), (7, 6, 6, 40.0)]
    assert curriculum.scenario_at(499_999).n_robots == 3
    assert curriculum.scenario_at(500_000).n_robots == 5
    assert curriculum.scenario_at(10**9).n_robots == 7
    assert all(s.scenario.n_vortices == 0 for s in paper_curriculum(currents=False).stages)


def test_the_dense_curriculum_adds_the_tests_densest_conditions_within_the_paper_budget():
    curriculum = dense_curriculum()
    assert [s.start_step for s in curriculum.stages] == [0, 375_000, 750_000, 1_125_000]
    last = curriculum.stages[3].scenario
    assert (last.n_robots, last.n_obstacles, last.n_vortices, last.min_start_goal) == (10, 6, 6, 40.0)
    assert [s.scenario for s in curriculum.stages[:3]] == [s.scenario for s in paper_curriculum(stage_steps=375_000).stages]
    assert named_curriculum("dense", currents=False).stages[3].scenario.n_vortices == 0
    assert named_curriculum("paper", currents=True, stage_steps=100).stages[2].start_step == 200
    with pytest.raises(ValueError, match="unknown curriculum 'dens'; choose one of paper, dense, reference"):
        named_curriculum("dens", currents=True)
    with pytest.raises(ValueError, match="needs a world with currents"):
        named_curriculum("reference", currents=False)


def test_curriculum_validation():
    with pytest.raises(ValueError, match="step 0"):
        Curriculum([CurriculumStage(10, ScenarioConfig())])
    with pytest.raises(ValueError, match="increasing"):
        Curriculum([CurriculumStage(0, ScenarioConfig()), CurriculumStage(0, ScenarioConfig())])
